// One box's card on the Station page: its preset and placement, its worker (connected, not
// answering, its process), phase, pressure, fault and its reason (a station hold says which
// box raised it), its pose and loads, and its own E-STOP (any operator, at any time).

import { h } from "../core/dom.js";
import { boxCommand } from "../core/station.js";
import { DOF_LABELS, LOAD_LABELS, inUnits } from "../control/quantities.js";

// The phases a fault or an e-stop leaves a box in (a fault reset clears them).
export const FAULTED = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);

/** `values` (SI, six) as "x 1.000 mm · y …", kinds by DOF (`kindOf(i)`). */
function sixShown(units, values, labels, kindOf) {
  if (!Array.isArray(values)) return "–";
  return values.map((v, i) => `${labels[i]} ${inUnits(units, kindOf(i), v)} ${units.label(kindOf(i))}`).join(" · ");
}

/** The placement as the control point's position and the axes' rotation, in the user's units. */
export function placementText(units, placement) {
  const pose = [...placement.position_m, ...placement.rotation_rad];
  return sixShown(units, pose, DOF_LABELS, units.poseKind);
}

/** What the station's hold word says of this box: who raised the hold it is held by, or null. */
export function holdText(state) {
  const worker = state.worker;
  const hold = worker?.station?.hold;
  if (!hold || !hold.counter || !FAULTED.has(worker.phase)) return null;
  const tick = hold.tick === null || hold.tick === undefined ? "" : ` at tick ${hold.tick}`;
  return hold.box === state.id ? `this box raised the station hold (${hold.kind}${tick})`
    : `held by box ${hold.box}'s ${hold.kind}${tick}`;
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
    preset: value("preset"), placement: value("placement"), worker: value("worker"), phase: value("phase"),
    pressure: value("pressure"), fault: value("fault"), pose: value("pose"), loads: value("loads"),
  };
  const labels = { preset: "Preset", placement: "Placement", worker: "Worker", phase: "Phase",
    pressure: "Pressure", fault: "Fault", pose: "Pose", loads: "Loads" };
  const estop = h("button", {
    type: "button", class: "estop box-estop", id: `station-estop-${id}`, dataset: { needs: "operator" },
    title: `Emergency stop of box ${id}: its hydraulics off at once`, onclick: stop,
  }, `E-STOP ${id}`);
  const element = h("article", { class: "panel box-card", "data-testid": `station-box-${id}`, dataset: { box: id } },
    h("div", { class: "box-card-head" }, h("h2", null, `Box ${id}`), estop),
    h("dl", { class: "box-card-fields" },
      Object.entries(fields).map(([name, dd]) => [h("dt", null, labels[name]), dd])));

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
    fields.preset.textContent = `${state.preset ?? state.hardware}${state.hardware === "simulated" ? " (simulated)" : ""}`;
    fields.placement.textContent = placementText(units, state.placement);
    const answering = worker !== null;
    fields.worker.textContent = answering ? `connected · ${state.process}`
      : `not answering · ${state.process}${state.error ? `: ${state.error}` : ""}`;
    fields.worker.dataset.state = answering && state.connected ? "ok" : "alarm";
    fields.phase.textContent = answering ? worker.phase : "–";
    fields.phase.dataset.state = answering && FAULTED.has(worker.phase) ? "alarm" : "";
    fields.pressure.textContent = answering ? worker.pressure : "–";
    fields.pressure.dataset.state = answering ? worker.pressure : "";
    const reason = answering ? [worker.fault_reason || worker.fault, holdText(state)].filter(Boolean).join("; ") : "";
    fields.fault.textContent = reason || (answering ? "none" : "–");
    fields.fault.dataset.state = reason ? "alarm" : "";
    fields.pose.textContent = answering ? sixShown(units, worker.measured_pose, DOF_LABELS, units.poseKind) : "–";
    fields.loads.textContent = sixShown(units, state.measured_load, LOAD_LABELS, units.loadKind);
    element.dataset.phase = answering ? worker.phase : "unknown";
  }

  return { element, update };
}
