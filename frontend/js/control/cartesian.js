// A Cartesian step: six DOFs, each in displacement or load control (mixed mode,
// report §5.3), targets in the user's units → the worker's ``step {target, load_axes}``.
//
// The targets are where the box is: a field the operator has not edited shows the
// measured value (telemetry) and follows it, refilled at once when the page opens,
// after every step, probe, e-stop, fault reset, pressure change and reconnection
// (a worker restart), and that measured value is what is sent for it. An edited field
// is marked ("edited") until the step is sent, *Reset to measured*, or the box moves or
// stops (a step or probe ends, an e-stop, a fault, a restart): an edit made before that
// is refilled too. Before *Send step* the page shows what will move, in stroke
// terms against the servo tolerance: ΔL = J_k·Δu (Eq. A.4, J_k at the measured pose
// from the worker's status), and a step whose stroke increments are all within the
// tolerance is not sent ("nothing to move").

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, numberInput, panel, selectInput, uid } from "./ui.js";
import { DOF_LABELS, DOF_NAMES, LOAD_LABELS, inUnits, readSI } from "./quantities.js";
import { outsideBand } from "./limits_check.js";

// How far the measured value may drift from an untouched field before it is refilled
// between the events that refill it at once (SI: m, rad, N, N·m): about the LVDTs'
// noise through the kinematics, so the last digit does not flicker at rest.
const FOLLOW_SI = { length: 3e-6, angle: 3e-6, force: 20, moment: 20 };
// The phases a fault or an e-stop leaves the box in.
const FAULTED = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);

export function cartesianPanel(ctx, machine) {
  const { units } = ctx;
  const slot = errorSlot();
  const rows = DOF_NAMES.map((name, i) => {
    const mode = selectInput([["displacement", "displacement"], ["load", "load"]], "displacement",
      { id: uid(`mode-${name}`), "data-testid": `ctl-mode-${name}`, "aria-label": `${DOF_LABELS[i]} control mode` });
    const target = numberInput("", { id: uid(`target-${name}`), "data-testid": `ctl-target-${name}`,
      "aria-label": `${DOF_LABELS[i]} target` });
    const unit = h("span", { class: "ctl-unit" }, "");
    const measured = h("output", { class: "live-value", "data-testid": `ctl-measured-${name}` }, "–");
    const mark = h("span", { class: "ctl-edited-mark", "data-testid": `ctl-edited-${name}` }, "edited");
    const row = { name, i, mode, target, unit, measured, mark, edited: false, shownSI: null, tr: null };
    mode.addEventListener("change", () => { relabel(row); setEdited(row, false); follow(row, true); showIncrements(); });
    target.addEventListener("input", () => { setEdited(row, true); showIncrements(); });
    return row;
  });
  const increments = h("p", { class: "ctl-increments", role: "status", "data-testid": "ctl-increments" }, "");
  let events = "";          // what refills the untouched fields at once when it changes
  let moves = "";           // what also discards the edits: the box moved or stopped (step, probe, e-stop, restart)

  const kindOf = (row) => (row.mode.value === "load" ? units.loadKind(row.i) : units.poseKind(row.i));
  const relabel = (row) => { row.unit.textContent = units.label(kindOf(row)); };
  const labelOf = (row) => (row.mode.value === "load" ? LOAD_LABELS[row.i] : DOF_LABELS[row.i]);

  /** The measured value of ``row``'s quantity (SI), or null before the first telemetry. */
  function measuredSI(row) {
    const { status, values } = machine.state;
    const signal = row.mode.value === "load" ? values.measured_load : values.measured_displacement;
    if (Array.isArray(signal)) return signal[row.i];
    if (row.mode.value !== "load" && status && Array.isArray(status.measured_pose)) return status.measured_pose[row.i];
    return null;
  }

  function setEdited(row, edited) {
    row.edited = edited;
    row.tr.classList.toggle("ctl-edited", edited);      // shows the mark (its room is kept: no shift)
  }

  /** An untouched field to the measured value: at once (``now``), or once it drifted past FOLLOW_SI. */
  function follow(row, now) {
    if (row.edited) return;
    const value = measuredSI(row);
    if (value === null) return;
    if (!now && row.shownSI !== null && Math.abs(value - row.shownSI) <= FOLLOW_SI[kindOf(row)]) return;
    row.target.value = inUnits(units, kindOf(row), value);
    row.shownSI = value;
  }

  function resetToMeasured() {
    rows.forEach((row) => { setEdited(row, false); follow(row, true); });
    showIncrements();
  }

  /** The targets (SI): an untouched field's is the measured value it shows (not its rounded
   * text); an edited one's is what was typed (throws naming the first that is not a number). */
  const targets = () => rows.map((row) => (!row.edited && row.shownSI !== null ? row.shownSI
    : readSI(units, kindOf(row), row.target, `${labelOf(row)} target`)));

  /**
   * What the step will do: ``lines`` (one per DOF that changes: "x moves +1.200 mm",
   * "Fz to 2.000 kN (load control)"), and ``nothing`` when no load axis is asked and
   * every stroke increment J_k·Δu is within the servo tolerance.
   */
  function plan(target) {
    const { status } = machine.state;
    const lines = [];
    const du = [0, 0, 0, 0, 0, 0];
    let loads = false;
    for (const row of rows) {
      const kind = kindOf(row);
      const now = measuredSI(row);
      if (row.mode.value === "load") {
        loads = true;
        lines.push(`${LOAD_LABELS[row.i]} to ${inUnits(units, kind, target[row.i])} ${units.label(kind)} (load control)`);
        continue;
      }
      if (now === null) continue;
      du[row.i] = target[row.i] - now;
      const shown = inUnits(units, kind, du[row.i]);
      // An untouched field differs from the measured value by the noise it follows within.
      if (Number(shown) !== 0 && (row.edited || Math.abs(du[row.i]) > FOLLOW_SI[kind])) {
        lines.push(`${DOF_LABELS[row.i]} moves ${du[row.i] > 0 ? "+" : ""}${shown} ${units.label(kind)}`);
      }
    }
    let nothing = false;
    if (!loads && status && Array.isArray(status.jacobian) && Array.isArray(status.servo_tolerance_m)) {
      const dl = status.jacobian.map((jrow) => jrow.reduce((sum, j, k) => sum + j * du[k], 0));
      nothing = dl.every((d, j) => Math.abs(d) < status.servo_tolerance_m[j]);
    } else if (!loads) {
      nothing = lines.length === 0;
    }
    return { lines, nothing };
  }

  function describe(step) {
    if (step.nothing) return "nothing to move: every target is within the servo tolerance of the measured pose";
    const moving = step.lines.length;
    return `${step.lines.join("; ")}${moving < 6 ? "; others stay" : ""}`;
  }

  function showIncrements() {
    let text;
    try {
      text = describe(plan(targets()));
    } catch (error) {
      text = error.message;
    }
    increments.textContent = text;
  }

  async function submit() {
    const target = targets();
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
    const step = plan(target);
    if (step.nothing) throw new Error(describe(step));
    const pressure = machine.state.status ? machine.state.status.pressure : "unknown";
    const confirmed = await confirmAction({
      title: loadAxes.length ? "Send this mixed step?" : "Send this step?",
      details: [...step.lines, step.lines.length < 6 ? "the other DOFs stay where they are" : null,
        `pressure stays ${pressure}`].filter(Boolean),
      confirm: "Send step",
    });
    if (!confirmed) return false;
    await ctx.sendCommand("step", { target, load_axes: loadAxes });
    rows.forEach((row) => setEdited(row, false));       // the step is on its way: the fields follow the box
    await machine.refresh();
    return true;
  }

  const table = h("table", { class: "ctl-table ctl-cartesian-table" },
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "DOF"), h("th", { scope: "col" }, "Control"),
      h("th", { scope: "col" }, "Target"), h("th", { scope: "col" }, "Unit"), h("th", { scope: "col" }, "Measured"))),
    h("tbody", {}, ...rows.map((row) => {
      row.tr = h("tr", {},
        h("th", { scope: "row" }, h("label", { for: row.target.id }, DOF_LABELS[row.i])),
        h("td", {}, row.mode), h("td", { class: "ctl-target-cell" }, row.target, row.mark), h("td", {}, row.unit),
        h("td", {}, row.measured));
      return row.tr;
    })));

  const resetButton = h("button", { type: "button", class: "ctl-secondary", "data-testid": "ctl-reset-measured" },
    "Reset to measured");
  resetButton.addEventListener("click", resetToMeasured);

  const element = panel("Cartesian move", "ctl-cartesian",
    h("div", { class: "ctl-scroll" }, table),
    increments,
    buttons(resetButton, actionButton("Send step", submit, slot, { className: "ctl-send-step", kind: "motion" })),
    slot);
  rows.forEach(relabel);
  // A reconnection (the server or the worker restarted): the box may be elsewhere.
  const offConnection = ctx.live.onConnection((connected) => {
    if (!connected) return;
    rows.forEach((row) => setEdited(row, false));
    events = "";
  });

  function update(state) {
    const { status } = state;
    // The step counter from the telemetry: a step's end is seen in the same sample as its phase.
    const steps = Number.isInteger(state.values.step) ? state.values.step : status && status.steps;
    const moved = JSON.stringify([status && status.pid, steps, FAULTED.has(machine.phase())]);
    if (moved !== moves) {
      if (moves) rows.forEach((row) => setEdited(row, false));    // an edit made before the box moved is stale
      moves = moved;
      events = "";
    }
    const key = JSON.stringify([machine.phase(), state.values.pressure_state, status && status.pressure]);
    const now = key !== events;
    events = key;
    for (const row of rows) {
      follow(row, now);
      const value = measuredSI(row);
      row.measured.textContent = value === null ? "–" : inUnits(units, kindOf(row), value);
    }
    showIncrements();
  }

  return { element, update, close: offConnection };
}
