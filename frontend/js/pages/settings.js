// Settings: a form generated from the backend's JSON schema (/api/settings/schema), so
// validation lives in one place (the server's errors are shown beside the form), the
// specimen attached, and named configurations: save, list, load into the worker,
// versions with a diff between two of them, import and export as JSON.
// Values travel in SI, as the schema's names say (_m, _s, _n ...). Lengths, angles,
// forces and moments are shown in the header's unit system (core/units.js), the SI value
// beside in muted text; a value left as shown is saved as the exact SI value it came
// from, a typed one converted back to SI.

import { h, clear } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { SYSTEMS, units } from "../core/units.js";

const ADMIN_SECTIONS = new Set(["limits", "heartbeat_timeout_s"]);   // the server lets only admins change them
const OPEN_SECTIONS = new Set(["hardware", "ramp_hold"]);

/** The schema node `node` refers to ($ref into $defs), with nullable `anyOf [X, null]` unwrapped. */
function resolve(node, defs) {
  if (node && node.$ref) return resolve({ ...defs[node.$ref.split("/").pop()], ...withoutRef(node) }, defs);
  if (node && Array.isArray(node.anyOf)) {
    const others = node.anyOf.filter((n) => n.type !== "null");
    if (others.length === 1 && others.length < node.anyOf.length) {
      return { ...resolve(others[0], defs), nullable: true, description: node.description ?? others[0].description,
        default: node.default };
    }
  }
  return node || {};
}

function withoutRef(node) {
  const { $ref, ...rest } = node;
  return rest;
}

function title(key) {
  return String(key).replace(/_/g, " ");
}

// ---- quantities ----------------------------------------------------------------------------
// Each number's quantity, from the configuration's models (control_worker/worker/config.py
// and the models it nests): "length", "angle", "force" or "moment", or one per element.
const POSE = ["length", "length", "length", "angle", "angle", "angle"];     // x y z rx ry rz
const LOAD = ["force", "force", "force", "moment", "moment", "moment"];     // Fx Fy Fz Mx My Mz
const QUANTITY_BY_PATH = [
  [/^mixed_mode\.(max_increment|noise_floor|max_step_displacement)$/, POSE],
  [/^mixed_mode\.load_tolerance$/, LOAD],
  [/^limits\.(displacement\.(lower|upper)|increment_cartesian)$/, POSE],
  [/^limits\.load\.(lower|upper)$/, LOAD],
  [/^limits\.(stroke\.(lower|upper)|increment_stroke)$/, "length"],
  [/^limits\.force\.(lower|upper)$/, "force"],
];
// The names' SI suffixes; a rate "…_per_m" or "…_per_n" is none of them.
const QUANTITY_BY_SUFFIX = [[/_m$/, "length"], [/_rad$/, "angle"], [/_n$/, "force"]];
const SUFFIX = /_(m|rad|n)$/;

/** The quantity of the number(s) at `path` (a kind, or an array of kinds per element), or null. */
function quantityOf(path) {
  for (const [pattern, kind] of QUANTITY_BY_PATH) if (pattern.test(path)) return kind;
  const key = path.split(".").pop();
  if (/_per_[a-z]+$/.test(key)) return null;
  for (const [pattern, kind] of QUANTITY_BY_SUFFIX) if (pattern.test(key)) return kind;
  return null;
}

function kindAt(quantity, k) {
  return Array.isArray(quantity) ? quantity[k] : quantity;
}

/** The label of a field with a quantity: its name without the SI suffix, and the units shown. */
function unitTitle(key, quantity) {
  const kinds = Array.isArray(quantity) ? [...new Set(quantity)] : [quantity];
  return `${title(String(key).replace(SUFFIX, ""))} (${kinds.map((k) => units.label(k)).join(", ")})`;
}

/** A display value in a number input: 6 significant digits (a value left as shown is saved as
 * the SI value it came from, so nothing is lost). */
function displayText(value) {
  return String(Number(value.toPrecision(6)));
}

/** An SI value in muted text: "2.0e-5", "0.5", "3000". */
function siText(value) {
  if (value === 0 || !Number.isFinite(value)) return String(value);
  const size = Math.abs(value);
  return size < 1e-3 || size >= 1e5 ? value.toExponential(1) : String(Number(value.toPrecision(4)));
}

/** "(2.0e-5 m)" beside a field, or for a vector "(2.0e-5 m, …, 1.0e-5 rad)"; empty in SI. */
function siNote(values, quantity) {
  if (units.system === "si") return "";
  if (values.every((v) => v === 0)) {
    const kinds = Array.isArray(quantity) ? [...new Set(quantity)] : [quantity];
    return `(0 ${kinds.map(siUnit).join(", ")})`;
  }
  const parts = values.map((v, k) => (Number.isFinite(v) ? `${siText(v)} ${siUnit(kindAt(quantity, k))}` : "–"));
  return `(${parts.join(", ")})`;
}

function siUnit(kind) {
  return { length: "m", angle: "rad", force: "N", moment: "N·m" }[kind];
}

/** A value from the schema's defaults alone (for a nullable section switched on). */
function defaultsOf(node, defs) {
  const n = resolve(node, defs);
  if (n.default !== undefined && n.default !== null) return structuredClone(n.default);
  if (n.type === "object" && n.properties) {
    return Object.fromEntries(Object.entries(n.properties).map(([k, p]) => [k, defaultsOf(p, defs)]));
  }
  return null;
}

let fieldCount = 0;
function fieldId(path) {
  fieldCount += 1;
  return `set-${path.replace(/[^a-z0-9]+/gi, "-")}-${fieldCount}`;
}

/**
 * One field of the form for schema `node` at `path` with `value`.
 * @returns {{el: HTMLElement, get: () => any}} `get()` throws an Error naming the field on bad input
 */
function field(key, node, value, path, ctx) {
  const n = resolve(node, ctx.defs);
  const label = title(key);
  const help = n.description ? h("small", { class: "field-help" }, n.description) : null;
  const member = unionMember(n, value, ctx);
  if (member) return section(key, { ...member, description: n.description ?? member.description }, value ?? {}, path, ctx);
  if (n.nullable && n.type === "object" && n.properties) return nullableSection(key, n, value, path, ctx);
  if (n.type === "object" && n.properties) return section(key, n, value ?? {}, path, ctx);
  const id = fieldId(path);
  if (n.const !== undefined) {          // a union's tag (hardware.kind): shown, set by the configuration file
    const input = h("input", { id, value: String(n.const), readonly: true, dataset: { path } });
    return row(label, id, input, help, () => n.const);
  }
  if (n.enum) {
    const select = h("select", { id, dataset: { path } },
      n.enum.map((option) => h("option", { value: option, selected: option === value }, option)));
    return row(label, id, select, help, () => select.value);
  }
  if (n.type === "boolean") {
    const box = h("input", { id, type: "checkbox", checked: Boolean(value), dataset: { path } });
    return row(label, id, box, help, () => box.checked);
  }
  const quantity = n.type === "number" || n.type === "array" ? quantityOf(path) : null;
  if ((n.type === "number" || n.type === "integer") && !n.nullable) {
    const input = numberInput(id, n, value, path, undefined, quantity);
    if (!quantity) return row(label, id, input, help, () => readNumber(input, n, path));
    const note = h("span", { class: "si-note muted" });
    const showSI = () => { note.textContent = siNote([siValue(input, quantity)], quantity); };
    input.addEventListener("input", showSI);
    showSI();
    return row(unitTitle(key, quantity), id, h("span", { class: "with-si" }, input, note), help,
      () => readNumber(input, n, path, quantity));
  }
  if (n.type === "string" && !n.nullable) {
    const input = h("input", { id, value: value ?? "", dataset: { path } });
    return row(label, id, input, help, () => input.value);
  }
  if (n.type === "array" && Array.isArray(n.prefixItems) && !n.nullable
      && n.prefixItems.every((item) => item.type === "number" || item.type === "integer")) {
    const inputs = n.prefixItems.map((item, k) => numberInput(k === 0 ? id : fieldId(`${path}.${k}`), item,
      value?.[k], `${path}.${k}`, `${label} [${k}]`, kindAt(quantity, k)));
    const read = () => inputs.map((input, k) => readNumber(input, n.prefixItems[k], `${path}.${k}`,
      kindAt(quantity, k)));
    if (!quantity) return row(label, id, h("div", { class: "vector" }, inputs), help, read);
    const note = h("div", { class: "si-note muted" });
    const showSI = () => {
      note.textContent = siNote(inputs.map((input, k) => siValue(input, kindAt(quantity, k))), quantity);
    };
    inputs.forEach((input) => input.addEventListener("input", showSI));
    showSI();
    return row(unitTitle(key, quantity), id, h("div", { class: "with-si" },
      h("div", { class: "vector" }, inputs), note), help, read);
  }
  // anything else (matrices, free-form objects, nullable values): JSON, empty for null
  const text = h("textarea", { id, rows: 3, dataset: { path }, spellcheck: "false" },
    value === null || value === undefined ? "" : JSON.stringify(value));
  return row(label, id, text, help, () => {
    if (!text.value.trim()) {
      if (n.nullable) return null;
      throw new Error(`${path}: enter a JSON value`);
    }
    try { return JSON.parse(text.value); } catch (error) { throw new Error(`${path}: not JSON (${error.message})`); }
  });
}

/** A number input; with a `kind` (a quantity) it shows `value` (SI) in the display unit of the
 * system in use (data-system), keeping the SI value it came from (data-si) and the text shown
 * (data-shown). */
function numberInput(id, node, value, path, ariaLabel, kind) {
  const known = value !== null && value !== undefined;
  const bound = (limit) => (limit === undefined || !kind ? limit : displayText(units.fromSI(kind, limit)));
  const shown = !known ? "" : kind ? displayText(units.fromSI(kind, value)) : String(value);
  return h("input", {
    id, type: "number", step: node.type === "integer" ? "1" : "any",
    dataset: !kind ? { path } : known ? { path, kind, system: units.system, si: String(value), shown }
      : { path, kind, system: units.system },
    min: bound(node.minimum ?? node.exclusiveMinimum), max: bound(node.maximum ?? node.exclusiveMaximum),
    value: shown, "aria-label": ariaLabel && kind ? `${ariaLabel} (${units.label(kind)})` : ariaLabel,
    class: "number",
  });
}

/** The SI value of a number input of `kind`: the one it was filled with while its text is
 * unchanged (exactly: no round trip through the display unit), else the typed value in SI,
 * converted from the system it was shown in (the header may have switched since). */
function siValue(input, kind) {
  if (input.dataset.si !== undefined && input.value === input.dataset.shown) return Number(input.dataset.si);
  const typed = Number(input.value);
  if (input.value.trim() === "" || !Number.isFinite(typed)) return NaN;
  const perSI = SYSTEMS[input.dataset.system][kind].perSI;
  return perSI === 1 ? typed : Number((typed / perSI).toPrecision(12));   // no …0000002 from the division
}

function readNumber(input, node, path, kind) {
  const number = Number(input.value);
  if (input.value.trim() === "" || !Number.isFinite(number)) throw new Error(`${path}: enter a number`);
  if (node.type === "integer" && !Number.isInteger(number)) throw new Error(`${path}: enter a whole number`);
  return kind ? siValue(input, kind) : number;
}

function row(label, id, control, help, get) {
  return { el: h("div", { class: "field" }, h("label", { for: id }, label), control, help), get };
}

function section(key, node, value, path, ctx) {
  const children = Object.entries(node.properties).map(([k, p]) => [k, field(k, p, value[k], path ? `${path}.${k}` : k, ctx)]);
  const body = h("div", { class: "section-body" }, children.map(([, c]) => c.el));
  const details = h("details", { class: "section", open: OPEN_SECTIONS.has(path), dataset: { path } },
    h("summary", null, title(key)), node.description ? h("p", { class: "field-help" }, node.description) : null,
    body);
  return { el: details, get: () => Object.fromEntries(children.map(([k, c]) => [k, c.get()])) };
}

/** For a union tagged by a discriminator (hardware: simulated or a driver), the schema of the
 * value's own kind; undefined for other nodes (and an unknown kind, then edited as JSON). */
function unionMember(node, value, ctx) {
  if (!Array.isArray(node.oneOf) || !node.discriminator) return undefined;
  const tag = node.discriminator.propertyName;
  const kind = value?.[tag] ?? node.default?.[tag];
  return node.oneOf.map((m) => resolve(m, ctx.defs)).find((m) => m.properties?.[tag]?.const === kind);
}

/** A section that may be null (e.g. limits: null = the preset's defaults), with a switch. */
function nullableSection(key, node, value, path, ctx) {
  const id = fieldId(`${path}-custom`);
  const toggle = h("input", { id, type: "checkbox", checked: value !== null && value !== undefined });
  const holder = h("div");
  let inner = null;
  const build = (start) => {
    inner = section(key, node, start, path, ctx);
    inner.el.open = true;
    clear(holder).append(inner.el);
  };
  if (toggle.checked) build(value);
  toggle.addEventListener("change", async () => {
    if (!toggle.checked) {
      inner = null;
      clear(holder);
      return;
    }
    build((ctx.nullDefaults[path] && await ctx.nullDefaults[path]()) ?? defaultsOf(node, ctx.defs));
  });
  const el = h("div", { class: "field nullable", dataset: { path } },
    h("div", { class: "nullable-head" }, toggle, h("label", { for: id }, `${title(key)}: set here`),
      h("small", { class: "field-help" }, node.description ?? "")),
    holder);
  return { el, get: () => (toggle.checked && inner ? inner.get() : null) };
}

/** The whole settings form; `wrap(key, el)` lets the page mark admin-only sections. */
function buildForm(schema, value, ctx) {
  const general = [];
  const sections = [];
  for (const [key, node] of Object.entries(schema.properties)) {
    const built = field(key, node, value[key], key, ctx);
    const el = ADMIN_SECTIONS.has(key)
      ? h("fieldset", { class: "admin-only", dataset: { needs: "admin" } },
        h("legend", null, "admin only"), built.el)
      : built.el;
    (built.el.tagName === "DETAILS" || built.el.classList.contains("nullable") ? sections : general)
      .push([key, built, el]);
  }
  const parts = [...sections, ...general];
  return {
    el: h("div", { class: "settings-sections" },
      sections.map(([, , el]) => el),
      general.length ? h("details", { class: "section", open: true },
        h("summary", null, "General"), h("div", { class: "section-body" }, general.map(([, , el]) => el))) : null),
    get: () => Object.fromEntries(parts.map(([key, built]) => [key, built.get()])),
  };
}

function showErrors(box, formRoot, error) {
  clear(box);
  formRoot.querySelectorAll(".invalid").forEach((el) => el.classList.remove("invalid"));
  if (!error) {
    box.hidden = true;
    return;
  }
  const problems = Array.isArray(error.detail?.detail) ? error.detail.detail : null;
  box.append(h("strong", null, problems ? "The server refused these settings:" : "Refused:"));
  if (problems) {
    box.append(h("ul", null, problems.map((p) => {
      const where = (p.loc || []).filter((part) => part !== "body").join(".");
      formRoot.querySelectorAll(`[data-path="${CSS.escape(where)}"]`).forEach((el) => el.classList.add("invalid"));
      return h("li", null, where ? h("code", null, where) : null, where ? ": " : "", p.msg);
    })));
  } else {
    box.append(h("p", null, error.message));
  }
  box.hidden = false;
}

function formatTime(iso) {
  const date = new Date(iso);
  return Number.isNaN(date.getTime()) ? iso : date.toLocaleString();
}

function shown(value) {
  return value === undefined ? "—" : JSON.stringify(value);
}

/**
 * The settings page.
 * @param {HTMLElement} root
 * @param {object} ctx the page context
 * @returns {{unmount(): void}}
 */
const PRESSURE_NAMES = ["off", "low", "high"];   // the telemetry's pressure_state

/** The top-level sections of two settings documents that differ. */
function changedSections(before, after) {
  const keys = new Set([...Object.keys(before ?? {}), ...Object.keys(after ?? {})]);
  return [...keys].filter((key) => JSON.stringify(before?.[key]) !== JSON.stringify(after?.[key]));
}

/**
 * With the hydraulics on, ask before new settings reach the worker: they take effect under
 * the specimen at once. Resolves true when pressure is off (nothing to ask) or confirmed.
 */
async function confirmUnderPressure(live, title, details, confirm) {
  const pressure = PRESSURE_NAMES[live.latest?.pressure_state];
  if (pressure === "off") return true;
  return confirmAction({
    title, confirm, danger: true,
    details: [`Pressure is ${pressure ?? "unknown"}: the worker takes them at once, with the specimen under load.`,
      ...details, "The box holds where it is; no motion starts."],
  });
}

export function mount(root, ctx) {
  const { api, live, sendCommand, toast } = ctx;
  let schema = null;
  let form = null;
  let alive = true;
  const unitsNote = h("p", { class: "muted", id: "settings-units" });
  const formHolder = h("form", { id: "settings-form", class: "settings-form", novalidate: true,
    onsubmit: (e) => { e.preventDefault(); apply(); } });
  const errors = h("div", { id: "settings-errors", class: "settings-errors", role: "alert", hidden: true });
  const applyButton = h("button", { type: "button", id: "settings-apply", class: "primary", dataset: { needs: "control" },
    onclick: () => apply() }, "Apply to the worker");
  const revertButton = h("button", { type: "button", id: "settings-revert", onclick: () => load() }, "Revert");
  const attachButton = h("button", { type: "button", id: "attach-specimen", dataset: { needs: "control" },
    onclick: attachSpecimen, title: "Bolt the simulated specimen on where the platform is now (pressure off)" },
  "Attach specimen");
  const configName = h("input", { id: "config-name", maxlength: 100, placeholder: "e.g. pier-2 cyclic" });
  const configComment = h("input", { id: "config-comment", maxlength: 500, placeholder: "what changed" });
  const configList = h("div", { id: "config-list" });
  const diffBox = h("div", { id: "config-diff", class: "config-diff" });
  const importFile = h("input", { id: "config-import", type: "file", accept: ".json,application/json",
    dataset: { needs: "operator" }, onchange: importConfiguration });

  clear(root).append(h("div", { class: "settings-page" },
    h("div", { class: "settings-main panel" },
      h("div", { class: "settings-head" },
        h("h2", null, "Settings in use"),
        h("div", { class: "button-row" }, applyButton, revertButton, attachButton)),
      unitsNote,
      errors,
      formHolder),
    h("aside", { class: "settings-side" },
      h("section", { class: "panel" },
        h("h2", null, "Save as a configuration"),
        h("label", { for: "config-name" }, "Name"), configName,
        h("label", { for: "config-comment" }, "Comment"), configComment,
        h("div", { class: "button-row" },
          h("button", { type: "button", id: "config-save", class: "primary", dataset: { needs: "operator" },
            onclick: saveConfiguration }, "Save"),
          h("label", { for: "config-import" }, "Import JSON"), importFile)),
      h("section", { class: "panel" }, h("h2", null, "Configurations"), configList),
      h("section", { class: "panel" }, h("h2", null, "Differences"), diffBox))));

  const formCtx = () => ({
    defs: schema.$defs || {},
    nullDefaults: { limits: () => api.get("/api/settings/limits").catch(() => null) },
  });

  function render(value) {
    unitsNote.textContent = units.system === "si"
      ? "SI units, as each name says. Limits and the watchdog: admins only."
      : `Lengths, angles and forces in ${["length", "angle", "force", "moment"].map((k) => units.label(k)).join(", ")} `
        + "(the header's units; SI beside, and saved in SI); other values SI, as each name says. "
        + "Limits and the watchdog: admins only.";
    const open = new Set([...formHolder.querySelectorAll("details[open]")].map((d) => d.dataset.path));
    form = buildForm(schema, value, formCtx());
    clear(formHolder).append(form.el);
    if (open.size) {
      formHolder.querySelectorAll("details[data-path]").forEach((d) => { d.open = open.has(d.dataset.path); });
    }
  }

  // Another unit system in the header: the same values (as typed, in SI) shown in it.
  const stopUnits = units.onChange(() => {
    if (!form) return;
    const value = collect();
    if (value) render(value);
  });

  async function load() {
    try {
      const [loadedSchema, value] = await Promise.all([
        schema ? Promise.resolve(schema) : api.get("/api/settings/schema"), api.get("/api/settings")]);
      if (!alive) return;
      schema = loadedSchema;
      render(value);
      showErrors(errors, formHolder, null);
    } catch (error) {
      if (alive) showErrors(errors, formHolder, error);
    }
  }

  function collect() {
    try {
      return form.get();
    } catch (error) {
      showErrors(errors, formHolder, error);
      return null;
    }
  }

  async function apply() {
    const document = collect();
    if (!document) return;
    try {
      const changed = changedSections(await api.get("/api/settings"), document);
      if (!await confirmUnderPressure(live, "Apply these settings now?",
        [changed.length ? `Changed: ${changed.join(", ")}.` : "Nothing changed from the settings in use."],
        "Apply")) return;
      render(await api.put("/api/settings", document));
      showErrors(errors, formHolder, null);
      window.dispatchEvent(new Event("lbcb-settings-changed"));
      toast("Settings loaded into the worker", "info");
    } catch (error) {
      showErrors(errors, formHolder, error);
    }
  }

  async function attachSpecimen() {
    try {
      const result = await sendCommand("attach_specimen");
      toast(`Specimen attached at t = ${Number(result.time_s).toFixed(2)} s`, "info");
    } catch (error) {
      toast(`Attach refused: ${error.message}`, "error");
    }
  }

  async function saveConfiguration() {
    const document = collect();
    if (!document) return;
    try {
      const saved = await api.post("/api/configurations",
        { name: configName.value.trim(), document, comment: configComment.value });
      showErrors(errors, formHolder, null);
      toast(`Saved ${saved.name} version ${saved.version}`, "info");
      await listConfigurations();
    } catch (error) {
      showErrors(errors, formHolder, error);
    }
  }

  async function importConfiguration() {
    const file = importFile.files[0];
    if (!file) return;
    try {
      let exported;
      try { exported = JSON.parse(await file.text()); } catch (error) { throw new Error(`${file.name}: not JSON`); }
      const saved = await api.post("/api/configurations/import", exported);
      toast(`Imported ${saved.name} as version ${saved.version}`, "info");
      await listConfigurations();
    } catch (error) {
      toast(`Import refused: ${error.message}`, "error");
    } finally {
      importFile.value = "";
    }
  }

  async function loadConfiguration(name, version) {
    try {
      const label = `${name}${version ? ` version ${version}` : ""}`;
      if (!await confirmUnderPressure(live, `Load the configuration ${label} now?`,
        [`Its settings replace those in use (limits, control point, tolerances, specimen).`], "Load")) return;
      const query = version ? `?version=${version}` : "";
      render(await api.post(`/api/configurations/${encodeURIComponent(name)}/load${query}`));
      showErrors(errors, formHolder, null);
      window.dispatchEvent(new Event("lbcb-settings-changed"));
      toast(`Loaded ${name}${version ? ` v${version}` : ""} into the worker`, "info");
    } catch (error) {
      showErrors(errors, formHolder, error);
    }
  }

  async function showDiff(name, a, b) {
    try {
      const diff = await api.get(`/api/configurations/${encodeURIComponent(name)}/diff?a=${a}&b=${b}`);
      clear(diffBox).append(
        h("p", null, `${name}: version ${diff.a} → ${diff.b}`),
        diff.changes.length
          ? h("table", { class: "diff-table" },
            h("thead", null, h("tr", null, h("th", null, "setting"), h("th", null, `v${diff.a}`), h("th", null, `v${diff.b}`))),
            h("tbody", null, diff.changes.map((c) => h("tr", null,
              h("td", null, h("code", null, c.path)), h("td", null, shown(c.missing === "a" ? undefined : c.a)),
              h("td", null, shown(c.missing === "b" ? undefined : c.b))))))
          : h("p", { class: "muted" }, "No differences."));
    } catch (error) {
      clear(diffBox).append(h("p", { class: "form-error" }, error.message));
    }
  }

  function configurationRow(latest) {
    const name = latest.name;
    const safeId = name.replace(/[^a-z0-9]+/gi, "-");
    const versionSelect = h("select", { id: `versions-${safeId}`, "aria-label": `Version of ${name}` },
      h("option", { value: String(latest.version) }, `v${latest.version} (latest)`));
    // Until the version list arrives, the diff compares the latest version with the one before.
    const previous = Math.max(1, latest.version - 1);
    const versionA = h("select", { "aria-label": `Diff ${name}: from version` },
      h("option", { value: String(previous) }, `v${previous}`));
    const versionB = h("select", { "aria-label": `Diff ${name}: to version` },
      h("option", { value: String(latest.version) }, `v${latest.version}`));
    const fillVersions = async () => {
      const all = await api.get(`/api/configurations/${encodeURIComponent(name)}/versions`);
      const options = (selected) => all.map((c) => h("option", { value: String(c.version), selected: c.version === selected },
        `v${c.version}${c.comment ? ` · ${c.comment.slice(0, 30)}` : ""}`));
      clear(versionSelect).append(...options(latest.version));
      clear(versionA).append(...options(previous));
      clear(versionB).append(...options(latest.version));
    };
    fillVersions().catch((error) => toast(error.message, "error"));
    return h("li", { class: "config-item", dataset: { name } },
      h("div", { class: "config-title" }, h("strong", null, name),
        h("span", { class: "muted" }, ` v${latest.version} · ${formatTime(latest.created_at)}`)),
      latest.comment ? h("div", { class: "muted" }, latest.comment) : null,
      h("div", { class: "button-row" }, versionSelect,
        h("button", { type: "button", class: "small config-load", dataset: { needs: "control" },
          onclick: () => loadConfiguration(name, Number(versionSelect.value)) }, "Load"),
        h("button", { type: "button", class: "small config-export",
          onclick: () => api.download(`/api/configurations/${encodeURIComponent(name)}/export?version=${versionSelect.value}`,
            `${safeId}-v${versionSelect.value}.json`).catch((error) => toast(error.message, "error")) }, "Export")),
      h("div", { class: "button-row" }, h("span", { class: "muted" }, "Diff"), versionA, h("span", null, "→"), versionB,
        h("button", { type: "button", class: "small config-diff-button",
          onclick: () => showDiff(name, versionA.value, versionB.value) }, "Show")));
  }

  async function listConfigurations() {
    try {
      const all = await api.get("/api/configurations");
      if (!alive) return;
      clear(configList).append(all.length
        ? h("ul", { class: "config-items" }, all.map(configurationRow))
        : h("p", { class: "muted" }, "None saved yet."));
    } catch (error) {
      if (alive) clear(configList).append(h("p", { class: "form-error" }, error.message));
    }
  }

  load();
  listConfigurations();
  return {
    unmount() {
      alive = false;
      stopUnits();
      clear(root);
    },
  };
}
