// The status bar on every page: box and preset, pressure, phase/step/iteration, who holds
// control (claim / release / request or take over), latched limit trips with their reset
// and the back-off move, how many are watching (and, for operators, who), and the connection. Trips and faults
// seen in the telemetry are also toasted.

import { h, clear } from "./dom.js";
import { watcherList } from "./watcher_list.js";

// control_worker/worker/service.py PHASES and PRESSURE_CODES, control_worker/limits.py LimitKind (bit order)
export const PHASES = ["idle", "balancing", "ramp", "converge", "hold", "mixed-iteration",
  "function-generator", "fault", "e-stop", "stopped", "watchdog-hold"];
export const PRESSURES = ["off", "low", "high"];
export const LIMIT_KINDS = ["actuator-stroke", "actuator-force", "cartesian-displacement", "cartesian-load",
  "command-increment", "following-error", "sensor", "kinematics", "actuator-command"];
const NEEDS_RESET = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);
const CONTROL_POLL_MS = 2000;
const BACK_OFF_POSE = [0, 0, 0, 0, 0, 0];     // the reference pose (m, rad): every band's centre

/** Names of the limit kinds whose bits are set in `bits`. */
export function latchedKinds(bits) {
  return LIMIT_KINDS.filter((_, k) => (bits >> k) & 1);
}

function item(label, ...value) {
  return h("div", { class: "sb-item" }, h("span", { class: "sb-label" }, label), ...value);
}

/**
 * Render the status bar into `root`.
 * @param {HTMLElement} root
 * @param {object} ctx the page context ({api, live, sendCommand, session, toast})
 * @returns {{unmount(): void}}
 */
export function mountStatusBar(root, ctx) {
  const { api, live, sendCommand, session, toast } = ctx;
  const v = (id) => h("span", { id, class: "sb-value live-value" }, "–");
  const box = h("span", { id: "sb-box", class: "sb-value" }, "–");
  const pressure = v("sb-pressure");
  const phase = v("sb-phase");
  const step = v("sb-step");
  const holder = h("span", { id: "sb-control", class: "sb-value" }, "–");
  const limits = v("sb-limits");
  const watchers = v("sb-watchers");
  const who = watcherList(api, session);
  const connection = h("span", { id: "sb-connection", class: "sb-value" }, "connecting…");
  const button = (id, label, needs, onclick, title) =>
    h("button", { id, type: "button", class: "small", dataset: { needs }, onclick, title, hidden: true }, label);
  const claim = button("sb-claim", "Claim", "operator", () => changeControl("/api/control/claim"),
    "Take control of the box");
  const release = button("sb-release", "Release", "operator", () => changeControl("/api/control/release"),
    "Give control back");
  const request = button("sb-request", "Request", "operator", requestControl, "Ask for control");
  const reset = button("sb-reset", "Reset", "control", resetTrips, "Reset the latched trips and the fault");
  const backOff = button("sb-backoff", "Back off", "control", backOffMove,
    "Move back to the reference pose (zero), inside every band");
  const stop = new AbortController();
  let previous = null;          // the last sample's phase and limit bits, for the toasts
  let tripped = false;          // a trip was seen: offer the back-off move
  let pollTimer = 0;

  clear(root).append(
    item("Box", box),
    item("Pressure", pressure),
    item("Phase", phase, step),
    item("Control", holder, claim, release, request),
    item("Limits", limits, reset, backOff),
    item("Watching", watchers, who.element),
    item("Server", connection));

  async function loadBox() {
    try {
      const settings = await api.get("/api/settings");
      const hardware = settings.hardware;      // simulated: the specimen; a real box: its driver
      const detail = hardware.kind === "driver" ? hardware.driver : hardware.specimen?.kind;
      box.textContent = `${hardware.preset}${detail && detail !== "none" ? ` · ${detail}` : ""}`;
    } catch (error) {
      box.textContent = "unknown";
    }
  }

  function showControl() {
    const me = session.user?.username;
    const who = session.holder;
    holder.textContent = who === null ? "nobody" : who === me ? `you (${me})` : who;
    holder.classList.toggle("sb-mine", who !== null && who === me);
    claim.hidden = who !== null || !session.isOperator();
    release.hidden = who === null || who !== me;
    request.hidden = who === null || who === me || !session.isOperator();
    request.textContent = session.isAdmin() ? "Take over" : "Request";
  }

  async function pollControl() {
    try {
      session.setHolder((await api.get("/api/control")).holder);
    } catch { /* the banner says the server is away; the next poll tries again */ }
    showControl();
  }

  async function changeControl(path) {
    try {
      session.setHolder((await api.post(path)).holder);
    } catch (error) {
      toast(error.message, "error");
      await pollControl();
    }
    showControl();
  }

  async function requestControl() {
    if (session.isAdmin()) {
      await changeControl("/api/control/claim?force=true");
      return;
    }
    // The backend has no hand-over request: say who holds it, and claim it once it is free.
    await pollControl();
    if (session.holder === null) await changeControl("/api/control/claim");
    else toast(`${session.holder} holds control: ask them to release it, then claim it.`, "info");
  }

  async function resetTrips() {
    try {
      await sendCommand("fault_reset");
      toast("Trips reset: only moves back inside the limits are allowed until clear", "info");
    } catch (error) {
      toast(`Reset refused: ${error.message}`, "error");
    }
  }

  async function backOffMove() {
    try {
      await sendCommand("move", { pose: BACK_OFF_POSE });
      tripped = false;
      toast("Backing off to the reference pose", "info");
    } catch (error) {
      toast(`Back-off refused: ${error.message}`, "error");
    }
  }

  async function toastFault(name) {
    let reason = "";
    try {
      const status = await sendCommand("status");
      reason = status.fault_reason ? `: ${status.fault_reason}` : "";
    } catch { /* the phase alone still says it */ }
    toast(`${name}${reason}`, "error");
  }

  function onSample(values) {
    const phaseName = PHASES[values.phase] ?? `phase ${values.phase}`;
    const bits = values.limit_state ?? 0;
    pressure.textContent = PRESSURES[values.pressure_state] ?? "–";
    pressure.dataset.state = PRESSURES[values.pressure_state] ?? "";
    phase.textContent = phaseName;
    phase.dataset.state = NEEDS_RESET.has(phaseName) ? "alarm" : "";
    step.textContent = `step ${values.step ?? "–"} · sub ${values.substep ?? "–"} · iter ${values.iteration ?? "–"}`;
    const kinds = latchedKinds(bits);
    limits.textContent = kinds.length ? `tripped: ${kinds.join(", ")}` : "ok";
    limits.dataset.state = kinds.length ? "alarm" : "ok";
    if (kinds.length) tripped = true;
    reset.hidden = !(kinds.length || NEEDS_RESET.has(phaseName));
    backOff.hidden = !tripped || NEEDS_RESET.has(phaseName) || kinds.length > 0;
    if (previous !== null) {
      const fresh = latchedKinds(bits & ~previous.bits);
      if (fresh.length) toast(`Limit tripped: ${fresh.join(", ")}`, "error");
      if (phaseName !== previous.phase && NEEDS_RESET.has(phaseName)) toastFault(phaseName);
    }
    previous = { bits, phase: phaseName };
  }

  const offSamples = live.subscribe((message) => {
    if (message.type !== "sample") return;
    onSample(message.values);
    watchers.textContent = String(message.watchers ?? live.watchers);
    who.countChanged(message.watchers ?? live.watchers);
  });
  const offConnection = live.onConnection((connected) => {
    connection.textContent = connected ? "live" : "reconnecting…";
    connection.dataset.state = connected ? "ok" : "alarm";
    if (connected) {
      previous = null;        // what was latched meanwhile is shown, not toasted
      loadBox();
      pollControl();
    }
  });
  const offSession = session.onChange(showControl);
  window.addEventListener("lbcb-settings-changed", loadBox, { signal: stop.signal });
  loadBox();
  pollControl();
  pollTimer = setInterval(pollControl, CONTROL_POLL_MS);

  return {
    unmount() {
      offSamples();
      offConnection();
      offSession();
      stop.abort();
      clearInterval(pollTimer);
      clear(root);
    },
  };
}
