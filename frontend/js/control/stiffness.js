// The initial stiffness: the K mixed mode starts from — measured on the
// specimen by the worker's probe (``measure_stiffness``: ± small displacements in each
// DOF within the limits and a force bound, least-squares 6×6 fit), else entered in the
// configuration (mixed_mode.initial_stiffness), else none and mixed steps are refused.
// Shows the worker's ``stiffness_status``: the K, its condition number and the warnings.

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { StiffnessTable } from "../charts/stiffness_table.js";
import { actionButton, buttons, errorSlot, panel, showError } from "./ui.js";
import { show } from "./quantities.js";

const SOURCES = {
  measured: "measured on the specimen in this worker session",
  configured: "entered in the configuration (mixed_mode.initial_stiffness)",
  none: "none: a mixed step is refused until one is measured or entered",
};

export function stiffnessPanel(ctx, machine) {
  const slot = errorSlot();
  const source = h("p", { class: "ctl-stiffness-source", role: "status", "data-testid": "ctl-stiffness-source" },
    "Initial stiffness: loading…");
  const progress = h("p", { class: "ctl-progress-text", role: "status", hidden: "", "data-testid": "ctl-stiffness-progress" });
  const tableBox = h("div", { class: "ctl-scroll", "data-testid": "ctl-stiffness-table", hidden: "" });
  const table = new StiffnessTable(tableBox, ctx.units, "the K mixed mode starts from (symmetric part of the fit)");
  const quality = h("p", { class: "ctl-hint", "data-testid": "ctl-stiffness-quality" }, "");
  const warnings = h("ul", { class: "ctl-stiffness-warnings", "data-testid": "ctl-stiffness-warnings" });
  let shownKey = "";
  let stopped = false;

  function render(status) {
    source.textContent = `Initial stiffness: ${SOURCES[status.source] || status.source}`;
    source.dataset.source = status.source;
    tableBox.hidden = !status.stiffness;
    if (status.stiffness) {
      table.set(status.stiffness);
      table.render();
    }
    const measurement = status.measurement;
    quality.textContent = measurement
      ? `last probe: condition number ${show(measurement.condition_number, 1)} (diagonally scaled K), `
        + `${measurement.iterations} probes${measurement.usable ? "" : ", not kept"}`
      : "";
    warnings.replaceChildren(...(measurement ? measurement.warnings : []).map((w) => h("li", {}, w)));
  }

  async function load() {
    try {
      const status = await ctx.sendCommand("stiffness_status", {});
      if (!stopped) render(status);
    } catch (error) {
      source.textContent = `Initial stiffness: ${error.message}`;
    }
  }

  async function measure() {
    const status = machine.state.status;
    const confirmed = await confirmAction({
      title: "Measure the specimen's stiffness?",
      details: ["the box moves: each DOF in turn by a small + and − displacement about the present pose, "
        + "within the limits and a force bound, and back to it",
      "the K measured (when usable) is the one the next mixed step starts from",
      `pressure stays ${status ? status.pressure : "as it is"}`],
      confirm: "Measure stiffness",
    });
    if (!confirmed) return false;
    await ctx.sendCommand("measure_stiffness", {});
    shownKey = "";                 // shown again once the probe has ended
    await machine.refresh();
    return true;
  }

  const element = panel("Initial stiffness", "ctl-stiffness", source, progress, tableBox, quality, warnings,
    h("p", { class: "ctl-hint" }, "Probes each DOF by a small ± displacement about the present pose, within the "
      + "limits and a force bound, and back; the box moves."),
    buttons(actionButton("Measure stiffness", measure, slot, { className: "ctl-stiffness-measure", kind: "motion" })),
    slot);

  /** The probe's progress while it runs; a reload after every change the status shows,
   * once the box is idle (a probe ends idle). */
  function update(state) {
    const status = state.status;
    const plan = status && status.plan;
    const at = plan && plan.name === "measure_stiffness" && plan.progress ? plan.progress : null;
    progress.hidden = !at;
    if (at) progress.textContent = `probing: ${at.of} ${at.index} of ${at.count}`;
    if (!status || status.phase !== "idle") return;
    const key = JSON.stringify([status.initial_stiffness, status.steps]);
    if (key === shownKey) return;
    shownKey = key;
    showError(slot, "");
    load();
  }

  load();         // the last known state at once, not after the first status
  return { element, update, close() { stopped = true; } };
}
