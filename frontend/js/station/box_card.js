// One box's card on the Station page: its preset and placement, its worker (connected, not
// answering, its process), phase, pressure, fault and its reason (a station hold says which
// box raised it), its pose and loads, and its own E-STOP (any operator, at any time).

import { h } from "../core/dom.js";
import { boxCommand } from "../core/station.js";
import { DOF_LABELS, LOAD_LABELS, inUnits } from "../control/quantities.js";

// The phases a fault or an e-stop leaves a box in (a fault reset clears them).
const FAULTED = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);

/** The units of a row of six (a pose's or a load's), e.g. "mm, deg". */
const unitsOf = (units, kindOf) => `${units.label(kindOf(0))}, ${units.label(kindOf(3))}`;

/** The fault of a box that answers, with what the station's hold word adds: the tick of the
 * hold it is held by (its worker's reason names the box: "station hold: box B e-stop"), or that
 * its own e-stop, trip or fault held every box. "" when it has none. */
export function faultText(state) {
  const worker = state.worker;
  const reason = worker.fault_reason || worker.fault || "";
  const link = worker.station;
  const hold = link?.hold;
  if (!reason || !hold?.counter || !FAULTED.has(worker.phase)) return reason;
  const tick = hold.tick === null || hold.tick === undefined ? "" : ` at tick ${hold.tick}`;
  if (reason.startsWith("station hold")) return `${reason}${tick}`;
  if (hold.box === state.id && link.hold_all) return `${reason}; it held every box (station hold${tick})`;
  return reason;
}

/**
 * A card for box `id`; `update(state)` shows one `box_states` entry of GET /api/station.
 * @param {object} ctx the page context (units, toast)
 * @param {string} id
 */
export function boxCard(ctx, id) {
  const { units, toast } = ctx;
  const value = (name) => h("dd", { "data-testid": `station-${id}-${name}` }, "–");
  const fields = {
    preset: value("preset"), worker: value("worker"), phase: value("phase"), pressure: value("pressure"),
    fault: value("fault"),
  };
  const labels = { preset: "Preset", worker: "Worker", phase: "Phase", pressure: "Pressure", fault: "Fault" };
  // Placement (the control point's position and the axes' rotation in the station), pose and loads: six each.
  const sixRow = (name, label, kindOf) => {
    const cells = DOF_LABELS.map(() => h("td", {}, "–"));
    const head = h("th", { scope: "row" }, "");
    return { name, label, kindOf, head, cells, tr: h("tr", { "data-testid": `station-${id}-${name}` }, head, cells) };
  };
  const six = [sixRow("placement", "Placement", units.poseKind), sixRow("pose", "Pose", units.poseKind),
    sixRow("loads", "Loads", units.loadKind)];
  six.forEach((row) => { row.head.textContent = `${row.label} (${unitsOf(units, row.kindOf)})`; });
  const estop = h("button", {
    type: "button", class: "estop box-estop", id: `station-estop-${id}`, dataset: { needs: "operator" },
    title: `Emergency stop of box ${id}: its hydraulics off at once`, onclick: stop,
  }, `E-STOP ${id}`);
  const element = h("article", { class: "panel box-card", "data-testid": `station-box-${id}`, dataset: { box: id } },
    h("div", { class: "box-card-head" }, h("h2", null, `Box ${id}`), estop),
    h("dl", { class: "box-card-fields" },
      Object.entries(fields).map(([name, dd]) => [h("dt", null, labels[name]), dd])),
    h("div", { class: "ctl-scroll" }, h("table", { class: "ctl-table box-card-six" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, ""),
        DOF_LABELS.map((label, i) => h("th", { scope: "col" }, `${label} · ${LOAD_LABELS[i]}`)))),
      h("tbody", {}, six.map((row) => row.tr)))));

  function showSix(row, values) {
    row.cells.forEach((cell, i) => {
      cell.textContent = Array.isArray(values) ? inUnits(units, row.kindOf(i), values[i]) : "–";
    });
  }

  async function stop() {
    try {
      await boxCommand(id, "estop");
      toast(`E-STOP: box ${id}'s hydraulics off`, "error", { key: `estop-${id}` });
    } catch (error) {
      toast(`E-STOP of box ${id} refused: ${error.message}`, "error");
    }
  }

  function update(state) {
    const worker = state.worker;
    const simulated = state.hardware === "simulated" ? " (simulated)" : "";
    fields.preset.textContent = `${state.preset ?? state.hardware}${simulated}`;
    showSix(six[0], [...state.placement.position_m, ...state.placement.rotation_rad]);
    const answering = worker !== null;
    fields.worker.textContent = answering ? `connected · ${state.process}`
      : `not answering · ${state.process}${state.error ? `: ${state.error}` : ""}`;
    fields.worker.dataset.state = answering && state.connected ? "ok" : "alarm";
    fields.phase.textContent = answering ? worker.phase : "–";
    fields.phase.dataset.state = answering && FAULTED.has(worker.phase) ? "alarm" : "";
    fields.pressure.textContent = answering ? worker.pressure : "–";
    fields.pressure.dataset.state = answering ? worker.pressure : "";
    const reason = answering ? faultText(state) : "";
    fields.fault.textContent = reason || (answering ? "none" : "–");
    fields.fault.dataset.state = reason ? "alarm" : "";
    showSix(six[1], answering ? worker.measured_pose : null);
    showSix(six[2], state.measured_load);
    element.dataset.phase = answering ? worker.phase : "unknown";
  }

  return { element, update };
}
