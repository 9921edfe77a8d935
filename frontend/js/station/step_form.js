// The station step (POST /api/station/step): a target per box in the user's units, in each
// box's own frame or the station's, any DOF of any box in load control (a load instead of a
// displacement: mixed mode across the boxes). Like the control page's targets, a field the
// operator has not edited shows the box's measured value and follows it, and that measured
// value is what is sent for it; an edited field is marked until the step is sent or
// *Reset to measured*. The confirmation says what moves on which box ("A: x +2.000 mm;
// B: z held at 120.000 kN; others stay"); the answer shows each box's end (converged,
// iterations, start tick, the pose it holds and its loads) or the refusal, naming the box.

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, field, panel, selectInput } from "../control/ui.js";
import { DOF_LABELS, DOF_NAMES, LOAD_LABELS, inUnits, readSI } from "../control/quantities.js";
import { toStation } from "./frame.js";

// How far the measured value may drift from an untouched field before it is refilled (SI:
// m, rad, N, N·m), as on the control page: the last digit does not flicker at rest.
const FOLLOW_SI = { length: 3e-6, angle: 3e-6, force: 20, moment: 20 };

/**
 * The station step form; `update(overview)` takes each GET /api/station answer.
 * @param {object} ctx the page context (api, units)
 * @param {(result: object) => void} onStepEnded told each answer (the page refreshes at once)
 */
export function stepForm(ctx, onStepEnded) {
  const { api, units } = ctx;
  const slot = errorSlot();
  const frame = selectInput([["box", "each box's own"], ["station", "the station's"]], "box",
    { "data-testid": "station-step-frame" });
  const body = h("tbody", {});
  const head = h("thead", {});
  const plan = h("p", { class: "station-step-plan", role: "status", "data-testid": "station-step-plan" }, "");
  const result = h("div", { class: "station-step-result", "data-testid": "station-step-result" });
  let rows = [];            // per box: {id, include, cells: [{i, input, load, unit, edited, shownSI}]}
  let overview = null;

  frame.addEventListener("change", () => { resetToMeasured(); });

  const stateOf = (id) => overview?.box_states.find((s) => s.id === id) ?? null;
  const kindOf = (cell) => (cell.load.checked ? units.loadKind(cell.i) : units.poseKind(cell.i));

  /** The measured value of a cell's quantity (SI, the frame chosen), or null while unknown. */
  function measuredSI(id, cell) {
    const state = stateOf(id);
    if (!state) return null;
    if (cell.load.checked) return Array.isArray(state.measured_load) ? state.measured_load[cell.i] : null;
    const pose = state.worker?.measured_pose;
    if (!Array.isArray(pose)) return null;
    return (frame.value === "station" ? toStation(state.placement, pose) : pose)[cell.i];
  }

  function setEdited(cell, edited) {
    cell.edited = edited;
    cell.td.classList.toggle("ctl-edited", edited);
  }

  function follow(id, cell, now) {
    if (cell.edited) return;
    const value = measuredSI(id, cell);
    if (value === null) return;
    if (!now && cell.shownSI !== null && Math.abs(value - cell.shownSI) <= FOLLOW_SI[kindOf(cell)]) return;
    cell.input.value = inUnits(units, kindOf(cell), value);
    cell.shownSI = value;
  }

  function resetToMeasured() {
    rows.forEach((row) => row.cells.forEach((cell) => { setEdited(cell, false); follow(row.id, cell, true); }));
    showPlan();
  }

  function buildRows(ids) {
    body.replaceChildren();
    head.replaceChildren(h("tr", {}, h("th", { scope: "col" }, "Box"), h("th", { scope: "col" }, "In the step"),
      DOF_LABELS.map((label, i) => h("th", { scope: "col" }, `${label} (${units.label(units.poseKind(i))})`))));
    rows = ids.map((id) => {
      const include = h("input", { type: "checkbox", checked: true, "data-testid": `station-step-${id}-include`,
        "aria-label": `box ${id} in the step` });
      include.addEventListener("change", showPlan);
      const cells = DOF_NAMES.map((name, i) => {
        const input = h("input", { type: "number", step: "any", inputmode: "decimal", class: "station-step-target",
          "data-testid": `station-step-${id}-${name}`, "aria-label": `box ${id} ${DOF_LABELS[i]} target` });
        const load = h("input", { type: "checkbox", "data-testid": `station-step-${id}-${name}-load`,
          "aria-label": `box ${id} ${DOF_LABELS[i]} in load control` });
        const unit = h("span", { class: "ctl-unit" }, "");
        const cell = { i, input, load, unit, edited: false, shownSI: null, td: null };
        cell.td = h("td", {}, h("div", { class: "station-step-cell" }, input, unit),
          h("label", { class: "station-step-load" }, load, "load"));
        input.addEventListener("input", () => { setEdited(cell, true); showPlan(); });
        load.addEventListener("change", () => {
          unit.textContent = load.checked ? units.label(kindOf(cell)) : "";
          setEdited(cell, false);
          follow(id, cell, true);
          showPlan();
        });
        return cell;
      });
      body.append(h("tr", { "data-testid": `station-step-${id}` }, h("th", { scope: "row" }, id),
        h("td", {}, include), cells.map((cell) => cell.td)));
      return { id, include, cells };
    });
  }

  /** The targets (SI) of the boxes in the step, their load axes, and what each will do. */
  function collect() {
    const targets = {};
    const loadAxes = {};
    const lines = [];
    let moves = false;
    for (const row of rows) {
      if (!row.include.checked) {
        lines.push(`${row.id}: not in this step (stays)`);
        continue;
      }
      // Its fields would hold the last pose it told: nothing is sent for a box that does not answer.
      if (!stateOf(row.id)?.worker) throw new Error(`box ${row.id} does not answer: where it is is not known`);
      const target = row.cells.map((cell) => (!cell.edited && cell.shownSI !== null ? cell.shownSI
        : readSI(units, kindOf(cell), cell.input, `box ${row.id} ${cell.load.checked ? LOAD_LABELS[cell.i]
          : DOF_LABELS[cell.i]} target`)));
      const changes = [];
      row.cells.forEach((cell) => {
        const kind = kindOf(cell);
        if (cell.load.checked) {
          changes.push(`${DOF_LABELS[cell.i]} held at ${inUnits(units, kind, target[cell.i])} ${units.label(kind)}`);
          (loadAxes[row.id] ??= []).push(DOF_NAMES[cell.i]);
          return;
        }
        const now = measuredSI(row.id, cell);
        if (now === null) return;
        const delta = target[cell.i] - now;
        const shown = inUnits(units, kind, delta);
        if (Number(shown) !== 0 && (cell.edited || Math.abs(delta) > FOLLOW_SI[kind])) {
          changes.push(`${DOF_LABELS[cell.i]} ${delta > 0 ? "+" : ""}${shown} ${units.label(kind)}`);
        }
      });
      moves = moves || changes.length > 0;
      targets[row.id] = target;
      lines.push(changes.length ? `${row.id}: ${changes.join("; ")}${changes.length < 6 ? "; others stay" : ""}`
        : `${row.id}: stays where it is`);
    }
    return { targets, loadAxes, lines, moves };
  }

  function showPlan() {
    try {
      const step = collect();
      plan.textContent = step.lines.join(" · ");
    } catch (error) {
      plan.textContent = error.message;
    }
  }

  async function submit() {
    const step = collect();
    if (!Object.keys(step.targets).length) throw new Error("no box is in the step: tick at least one");
    if (!step.moves) throw new Error("nothing to move: every target is the measured value");
    if (frame.value === "station" && Object.keys(step.loadAxes).length) {
      throw new Error("load control is offered in each box's own frame: choose it for a step with loads");
    }
    const confirmed = await confirmAction({
      title: "Send the station step?",
      details: [...step.lines,
        `Targets in ${frame.value === "station" ? "the station's frame" : "each box's own frame"}; every box starts `
        + "on the same tick and holds until all have ended. A box that refuses makes every box hold."],
      confirm: "Send station step",
    });
    if (!confirmed) return false;
    result.replaceChildren(h("p", { class: "muted" }, "Station step under way…"));
    try {
      const answer = await api.post("/api/station/step", {
        targets: step.targets, frame: frame.value, load_axes: step.loadAxes,
      });
      showResult(answer);
      onStepEnded(answer);
    } catch (error) {
      result.replaceChildren(h("p", { class: "ctl-error", "data-testid": "station-step-refused" },
        `Refused: ${error.message}`));
      throw error;
    } finally {
      rows.forEach((row) => row.cells.forEach((cell) => setEdited(cell, false)));
    }
    return true;
  }

  function showResult(answer) {
    const six = (values, kindOf) => (Array.isArray(values)
      ? values.map((v, i) => inUnits(units, kindOf(i), v)).join(", ") : "–");
    const boxes = Object.entries(answer.boxes);
    result.replaceChildren(
      h("p", { class: answer.converged ? "station-step-ok" : "ctl-error", "data-testid": "station-step-verdict" },
        `Station step ${answer.station_step}: ${answer.converged ? "converged" : "not converged"}`
        + ` · ${answer.iterations} iteration${answer.iterations === 1 ? "" : "s"}`),
      h("div", { class: "ctl-scroll" }, h("table", { class: "ctl-table" },
        h("thead", {}, h("tr", {}, ["Box", "Converged", "Phase", "Start tick",
          `Held pose (${units.label("length")}, ${units.label("angle")})`,
          `Loads (${units.label("force")}, ${units.label("moment")})`, "Load error"]
          .map((t) => h("th", { scope: "col" }, t)))),
        h("tbody", {}, boxes.map(([id, box]) => h("tr", { "data-testid": `station-step-result-${id}` },
          h("th", { scope: "row" }, id), h("td", {}, box.converged ? "yes" : "no"), h("td", {}, box.phase),
          h("td", {}, box.start_tick ?? "–"), h("td", {}, six(box.measured, units.poseKind)),
          h("td", {}, six(box.loads, units.loadKind)),
          h("td", {}, answer.load_error?.[id] ? six(answer.load_error[id], units.loadKind) : "–")))))));
  }

  const table = h("div", { class: "ctl-scroll" }, h("table", { class: "ctl-table station-step-table" }, head, body));
  const element = panel("Station step", "station-step",
    h("p", { class: "ctl-hint" }, "A target for each box in the step; tick load to give a DOF a load instead "
      + "(mixed mode across the boxes). Untouched fields follow the measured values."),
    field("Frame", frame), table, plan,
    buttons(h("button", { type: "button", "data-testid": "station-step-reset", onclick: resetToMeasured },
      "Reset to measured"),
    actionButton("Send station step", submit, slot, { className: "station-step-send", kind: "motion" })),
    slot, result);

  let ids = "";
  return {
    element,
    update(next) {
      overview = next;
      const nextIds = next.box_states.map((s) => s.id).join();
      if (nextIds !== ids) {
        ids = nextIds;
        buildRows(next.box_states.map((s) => s.id));
      }
      rows.forEach((row) => row.cells.forEach((cell) => follow(row.id, cell, false)));
      showPlan();
    },
  };
}
