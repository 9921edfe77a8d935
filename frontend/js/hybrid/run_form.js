// A new hybrid run: a shipped example (GET /api/hybrid/examples) or a model JSON file
// from this computer, created with POST /api/hybrid/runs. The server validates the model;
// its reason for refusing one (422) is shown beside the form and nothing is created.

import { h } from "../core/dom.js";
import { actionButton, buttons, errorSlot, field, panel, showError } from "../control/ui.js";
import { sitesList } from "./sites.js";

const FILE_CHOICE = "file";
const MAX_FILE_BYTES = 64 * 1024;        // the backend's body limit (backend/api/body_limit.py)

/**
 * The "New run" panel.
 * @param {object} ctx the shell's context (api, toast)
 * @param {(run: object) => void} onCreated called with the run the server created
 * @returns {{element: HTMLElement, close(): void}}
 */
export function runForm(ctx, onCreated) {
  const slot = errorSlot();
  slot.id = "hybrid-form-error";
  let examples = [];
  let fileModel = null;            // {name, model} of the file loaded
  const choice = h("select", { id: "hybrid-model-choice", onchange: describe },
    h("option", { value: "" }, "loading the examples…"));
  const file = h("input", { type: "file", id: "hybrid-model-file", accept: ".json,application/json",
    onchange: () => loadFile() });
  const description = h("p", { class: "muted hybrid-model-description", id: "hybrid-model-description" });
  let sites = sitesList(null, "hybrid-model-sites");     // where each substructure of the model chosen runs
  let closed = false;

  function options() {
    const list = examples.map((example, i) => h("option", { value: String(i) }, `Example: ${example.name}`));
    if (fileModel) list.push(h("option", { value: FILE_CHOICE }, `File: ${fileModel.name}`));
    if (!list.length) list.push(h("option", { value: "" }, "no example: load a model file"));
    const selected = choice.value;
    choice.replaceChildren(...list);
    if ([...choice.options].some((o) => o.value === selected)) choice.value = selected;
  }

  function chosen() {
    if (choice.value === FILE_CHOICE) return fileModel;
    return examples[Number(choice.value)] ?? null;
  }

  function describe() {
    const model = chosen();
    description.textContent = model
      ? [model.description || model.model?.description || "", stepsText(model.model)].filter(Boolean).join(" · ")
      : "";
    const next = sitesList(model?.model ?? null, "hybrid-model-sites");
    sites.replaceWith(next);
    sites = next;
  }

  function stepsText(model) {
    const integrator = model?.integrator;
    if (!integrator) return "";
    const dofs = Array.isArray(model.dofs) ? `${model.dofs.length} DOF${model.dofs.length === 1 ? "" : "s"}` : "";
    const steps = integrator.steps ? `${integrator.steps} steps` : "the whole record";
    return [dofs, `Δt ${integrator.dt_s} s`, steps].filter(Boolean).join(", ");
  }

  async function loadExamples() {
    try {
      examples = await ctx.api.get("/api/hybrid/examples");
    } catch (error) {
      if (!closed) showError(slot, `Examples: ${error.message}`);
      examples = [];
    }
    if (closed) return;
    options();
    describe();
  }

  async function loadFile() {
    showError(slot, "");
    const picked = file.files[0];
    if (!picked) return;
    file.value = "";               // picking the same file again (edited) loads it again
    if (picked.size > MAX_FILE_BYTES) {
      showError(slot, `${picked.name}: larger than ${MAX_FILE_BYTES / 1024} KiB`);
      return;
    }
    const text = await picked.text();
    let model;
    try {
      model = JSON.parse(text);
    } catch (error) {
      showError(slot, `${picked.name} is not JSON: ${error.message}`);
      return;
    }
    if (model === null || typeof model !== "object" || Array.isArray(model)) {
      showError(slot, `${picked.name}: a model file holds one JSON object`);
      return;
    }
    fileModel = { name: picked.name, description: model.description, model };
    options();
    choice.value = FILE_CHOICE;
    describe();
  }

  async function create() {
    const model = chosen();
    if (!model) throw new Error("choose an example or load a model file");
    const run = await ctx.api.post("/api/hybrid/runs", { model: model.model });
    ctx.toast(`hybrid run ${run.id} created`, "info");
    onCreated(run);
  }

  const element = panel("New run", "hybrid-form",
    field("Model", choice),
    field("Or load a model file (JSON)", file),
    description,
    sites,
    buttons(actionButton("Create run", create, slot, { className: "hybrid-create" })),
    slot);
  element.id = "hybrid-new-run";
  loadExamples();
  return { element, close() { closed = true; } };
}
