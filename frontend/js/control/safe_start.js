// Safe start (report §5.4.1): auto-balance with its progress, pressure off/low/high
// (the interlock refuses until balanced: its reason is shown), trips and their reset, cancel.

import { h } from "../core/dom.js";
import { confirmAction } from "../core/confirm.js";
import { actionButton, buttons, errorSlot, panel } from "./ui.js";
import { latchedKinds, PRESSURES } from "./machine_state.js";

const PRESSURE_WAIT_MS = 5000;     // for the worker to report low before high is asked

/** Auto-balance done, 0-1: 1 − max|servo error now| / max|servo error when it began| (null: unknown). */
function balanceFraction(start, now) {
  if (!start || !now) return null;
  const first = Math.max(...start.map(Math.abs));
  if (!(first > 0)) return 1;
  return Math.min(1, Math.max(0, 1 - Math.max(...now.map(Math.abs)) / first));
}

export function safeStartPanel(ctx, machine) {
  const slot = errorSlot();
  const readout = {
    phase: h("output", { class: "live-value", "data-testid": "ctl-phase" }, "–"),
    pressure: h("output", { class: "live-value", "data-testid": "ctl-pressure" }, "–"),
    balanced: h("output", { class: "live-value", "data-testid": "ctl-balanced" }, "–"),
    trips: h("output", { class: "live-value", "data-testid": "ctl-trips" }, "none"),
  };
  const progress = h("progress", { max: "1", class: "ctl-progress", "aria-label": "auto-balance progress" });
  const progressText = h("span", { class: "ctl-hint", "data-testid": "ctl-balance-progress" }, "");
  const fault = h("p", { class: "ctl-fault", role: "status", hidden: "", "data-testid": "ctl-fault" });
  let balanceStart = null;

  const send = (method, params = {}) => async () => {
    await ctx.sendCommand(method, params);
    await machine.refresh();
  };

  /** The pressure now: the telemetry's, else the status's. */
  function pressureNow() {
    const code = machine.state.values.pressure_state;
    if (Number.isInteger(code)) return PRESSURES[code];
    return machine.state.status ? machine.state.status.pressure : "";
  }

  /** Ask the status until the worker reports ``state``; throws after PRESSURE_WAIT_MS. */
  async function reported(state) {
    const deadline = Date.now() + PRESSURE_WAIT_MS;
    for (;;) {
      await machine.refresh();
      if (machine.state.status && machine.state.status.pressure === state) return;
      if (Date.now() > deadline) {
        throw new Error(`pressure ${state} was asked but the worker still reports `
          + `${machine.state.status ? machine.state.status.pressure : "nothing"}: high is not asked`);
      }
      await new Promise((resolve) => setTimeout(resolve, 100));
    }
  }

  /**
   * Switch pressure to ``state``. A rise is confirmed first, saying what it does; from
   * off, high goes through low: low is asked, the worker's report of low awaited, then high
   * (the worker itself refuses off → high).
   */
  const pressure = (state) => async () => {
    const present = pressureNow();
    const rising = PRESSURES.indexOf(state) > PRESSURES.indexOf(present);
    // Not balanced: the worker refuses any rise and says why; nothing to confirm.
    const refused = machine.state.status && !machine.state.status.balanced;
    if (rising && !refused) {
      const viaLow = state === "high" && present === "off";
      const confirmed = await confirmAction({
        title: `Raise pressure to ${state}?`,
        details: [
          state === "low" ? "hydraulics on at low pressure: the pistons hold the balanced command"
            : "high pressure: the actuators' full force is available to move the specimen",
          viaLow ? "from off it goes through low: low first, then high once the worker reports low" : null,
        ].filter(Boolean),
        confirm: `Raise to ${state}`,
        danger: state === "high",
      });
      if (!confirmed) return false;
      if (viaLow) {
        await ctx.sendCommand("pressure", { state: "low" });
        await reported("low");
      }
    }
    await ctx.sendCommand("pressure", { state });
    await machine.refresh();
    return true;
  };
  const pressureButtons = PRESSURES.map((state) =>
    actionButton(`Pressure ${state}`, pressure(state), slot,
      { className: `ctl-pressure-${state}`, kind: "pressure" }));

  const element = panel("Safe start", "ctl-safe-start",
    h("dl", { class: "ctl-readout" },
      h("dt", {}, "Phase"), h("dd", {}, readout.phase),
      h("dt", {}, "Pressure"), h("dd", {}, readout.pressure),
      h("dt", {}, "Balanced"), h("dd", {}, readout.balanced),
      h("dt", {}, "Latched trips"), h("dd", {}, readout.trips)),
    fault,
    h("div", { class: "ctl-field" }, progress, progressText),
    buttons(actionButton("Auto-balance", send("auto_balance"), slot, { kind: "pressure" }), ...pressureButtons),
    buttons(actionButton("Reset trips / fault", send("fault_reset"), slot, { kind: "fault_reset" }),
      actionButton("Cancel motion", send("cancel"), slot, { kind: "cancel" })),
    slot);

  function update(state) {
    const status = state.status;
    const phase = machine.phase();
    readout.phase.textContent = phase || "–";
    const pressureCode = state.values.pressure_state;
    readout.pressure.textContent = Number.isInteger(pressureCode) ? PRESSURES[pressureCode]
      : status ? status.pressure : "–";
    readout.balanced.textContent = status ? (status.balanced ? "yes" : "no") : "–";
    const trips = latchedKinds(state.values.limit_state || 0);
    readout.trips.textContent = trips.length ? trips.join(", ") : "none";
    element.classList.toggle("ctl-tripped", trips.length > 0);
    const reason = state.statusError ? `worker status unavailable: ${state.statusError}`
      : status && status.fault ? `${status.fault}: ${status.fault_reason}` : "";
    fault.textContent = reason;
    fault.hidden = !reason;
    const servo = state.values.servo_error;
    if (phase === "balancing") {
      if (!balanceStart && Array.isArray(servo)) balanceStart = servo.slice();
      const done = balanceFraction(balanceStart, servo);
      if (done === null) progress.removeAttribute("value");
      else progress.value = done;
      progressText.textContent = done === null ? "balancing…" : `balancing… ${Math.round(done * 100)} %`;
    } else {
      balanceStart = null;
      const balanced = Boolean(status && status.balanced);
      progress.value = balanced ? 1 : 0;
      progressText.textContent = balanced ? "balanced" : "not balanced";
    }
  }

  return { element, update };
}
