// A Cartesian step: six DOFs, each in displacement or load control (mixed mode,
// report §5.3), targets in the user's units → the worker's ``step {target, load_axes}``.

import { h } from "../core/dom.js";
import { actionButton, buttons, errorSlot, numberInput, panel, selectInput, uid } from "./ui.js";
import { DOF_LABELS, DOF_NAMES, LOAD_LABELS, inUnits, readSI } from "./quantities.js";
import { outsideBand } from "./limits_check.js";

export function cartesianPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const rows = DOF_NAMES.map((name, i) => {
    const mode = selectInput([["displacement", "displacement"], ["load", "load"]], "displacement",
      { id: uid(`mode-${name}`), "data-testid": `ctl-mode-${name}`, "aria-label": `${DOF_LABELS[i]} control mode` });
    const target = numberInput("0", { id: uid(`target-${name}`), "data-testid": `ctl-target-${name}`,
      "aria-label": `${DOF_LABELS[i]} target` });
    const unit = h("span", { class: "ctl-unit" }, "");
    const measured = h("output", { class: "live-value", "data-testid": `ctl-measured-${name}` }, "–");
    const row = { name, i, mode, target, unit, measured };
    mode.addEventListener("change", () => { relabel(row); fill(row); });
    return row;
  });
  let filled = false;

  const kindOf = (row) => (row.mode.value === "load" ? units.loadKind(row.i) : units.poseKind(row.i));
  const relabel = (row) => { row.unit.textContent = units.label(kindOf(row)); };

  /** The present value of ``row``'s quantity (SI): target pose for displacement, measured load for load. */
  function present(row) {
    const { status, values } = machine.state;
    if (row.mode.value === "load") return Array.isArray(values.measured_load) ? values.measured_load[row.i] : 0;
    if (status && Array.isArray(status.target_pose)) return status.target_pose[row.i];
    return Array.isArray(values.measured_displacement) ? values.measured_displacement[row.i] : 0;
  }

  function fill(row) {
    row.target.value = inUnits(units, kindOf(row), present(row));
  }

  async function submit() {
    const target = rows.map((row) => readSI(units, kindOf(row), row.target,
      `${row.mode.value === "load" ? LOAD_LABELS[row.i] : DOF_LABELS[row.i]} target`));
    const loadAxes = rows.filter((row) => row.mode.value === "load").map((row) => row.name);
    const limits = machine.state.limits;
    if (limits) {
      const format = (j, v) => `${inUnits(units, kindOf(rows[j]), v)} ${units.label(kindOf(rows[j]))}`;
      const loadIndices = rows.filter((row) => row.mode.value === "load").map((row) => row.i);
      const displacementIndices = rows.filter((row) => row.mode.value !== "load").map((row) => row.i);
      const displacement = outsideBand(limits.displacement, [target], DOF_LABELS, format, displacementIndices);
      const load = outsideBand(limits.load, [target], LOAD_LABELS, format, loadIndices);
      const problems = [...displacement, ...load];
      if (problems.length) throw new Error(`refused, outside the limits: ${problems.join("; ")}`);
    }
    await ctx.sendCommand("step", { target, load_axes: loadAxes });
    await machine.refresh();
  }

  const table = h("table", { class: "ctl-table ctl-cartesian-table" },
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "DOF"), h("th", { scope: "col" }, "Control"),
      h("th", { scope: "col" }, "Target"), h("th", { scope: "col" }, "Unit"), h("th", { scope: "col" }, "Measured"))),
    h("tbody", {}, ...rows.map((row) => h("tr", {},
      h("th", { scope: "row" }, h("label", { for: row.target.id }, DOF_LABELS[row.i])),
      h("td", {}, row.mode), h("td", {}, row.target), h("td", {}, row.unit), h("td", {}, row.measured)))));

  const fillButton = h("button", { type: "button", class: "ctl-secondary" }, "Fill with present values");
  fillButton.addEventListener("click", () => rows.forEach(fill));

  const element = panel("Cartesian move", "ctl-cartesian",
    h("div", { class: "ctl-scroll" }, table),
    buttons(fillButton, actionButton("Send step", submit, slot, { className: "ctl-send-step" })),
    slot);
  rows.forEach(relabel);

  function update(state) {
    if (!filled && state.status) {
      rows.forEach(fill);
      filled = true;
    }
    for (const row of rows) {
      const signal = row.mode.value === "load" ? state.values.measured_load : state.values.measured_displacement;
      row.measured.textContent = Array.isArray(signal) ? inUnits(units, kindOf(row), signal[row.i]) : "–";
    }
  }

  return { element, update };
}
