// The status bar on every page: box and preset, pressure, phase/step/iteration, who holds
// control (claim / release / request, or take over with a reason; a request's prompt to its
// holder and its wait for the requester: core/handover.js), latched limit trips with their reset
// and the back-off move, how many are watching (and, for operators, who), and the connection. Trips and faults
// seen in the telemetry are also toasted. On a station of several boxes it is box A's bar
// ("A: preset"), and its Reset clears every box's faults (a station e-stop stops them all).

import { h, clear } from "./dom.js";
import { watcherList } from "./watcher_list.js";
import { askReason, handoverLine } from "./handover.js";

// control_worker/worker/service.py PHASES and PRESSURE_CODES, control_worker/limits.py LimitKind (bit order)
export const PHASES = ["idle", "balancing", "ramp", "converge", "hold", "mixed-iteration",
  "function-generator", "fault", "e-stop", "stopped", "watchdog-hold", "continuous"];
export const PRESSURES = ["off", "low", "high"];
export const LIMIT_KINDS = ["actuator-stroke", "actuator-force", "cartesian-displacement", "cartesian-load",
  "command-increment", "following-error", "sensor", "kinematics", "actuator-command"];
const NEEDS_RESET = new Set(["fault", "e-stop", "stopped", "watchdog-hold"]);
const CONTROL_POLL_MS = 2000;
const CONTROL_POLL_WAITING_MS = 1000;   // while a request concerns this user: its answer shows sooner
const FRESH_NOTICE_S = 3;               // a page (re)loaded this soon after a handover still says it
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
  const { api, live, sendCommand, session, toast, station } = ctx;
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
  const request = button("sb-request", "Request", "operator", requestControl,
    "Ask the holder for control: they accept or decline");
  const takeover = button("sb-takeover", "Take over", "admin", takeOver,
    "Take control over from the holder, with a reason (the box holds first)");
  const handover = handoverLine({
    accept: () => changeControl("/api/control/request/accept"),
    decline: () => changeControl("/api/control/request/decline"),
    withdraw: () => changeControl("/api/control/request/withdraw"),
  });
  const reset = button("sb-reset", "Reset", "control", resetTrips, "Reset the latched trips and the fault");
  const backOff = button("sb-backoff", "Back off", "control", backOffMove,
    "Move back to the reference pose (zero), inside every band");
  const stop = new AbortController();
  let previous = null;          // the last sample's phase and limit bits, for the toasts
  let tripped = false;          // a trip was seen: offer the back-off move
  let pollTimer = 0;
  let tickTimer = 0;
  let control = null;           // the last GET /api/control answer
  let lastNotice = null;        // the last handover notice toasted (its seq)

  clear(root).append(
    item("Box", box),
    item("Pressure", pressure),
    item("Phase", phase, step),
    item("Control", holder, claim, release, request, takeover, handover.element),
    item("Limits", limits, reset, backOff),
    item("Watching", watchers, who.element),
    item("Server", connection));

  async function loadBox() {
    try {
      const settings = await api.get("/api/settings");
      const hardware = settings.hardware;      // simulated: the specimen; a real box: its driver
      const detail = hardware.kind === "driver" ? hardware.driver : hardware.specimen?.kind;
      box.textContent = `${station.multi ? "A: " : ""}${hardware.preset}${detail && detail !== "none" ? ` · ${detail}` : ""}`;
    } catch (error) {
      box.textContent = "unknown";
    }
  }

  function showControl() {
    const me = session.user?.username;
    const who = session.holder;
    const pending = control?.request ?? null;
    holder.textContent = who === null ? "nobody" : who === me ? `you (${me})` : who;
    holder.classList.toggle("sb-mine", who !== null && who === me);
    claim.hidden = who !== null || !session.isOperator();
    release.hidden = who === null || who !== me;
    request.hidden = who === null || who === me || !session.isOperator() || session.isAdmin()
      || pending?.by === me;
    takeover.hidden = who === null || who === me || !session.isAdmin();
  }

  /** Toast each handover notice once: those of this poll newer than the last one toasted. */
  function toastNotices(notices) {
    for (const notice of notices) {
      const fresh = lastNotice === null ? notice.age_s <= FRESH_NOTICE_S : notice.seq > lastNotice;
      if (fresh) {
        const alarm = notice.kind === "control-session-ended" || notice.kind === "control-takeover";
        toast(notice.message, alarm ? "error" : "info", { key: `handover-${notice.seq}` });
      }
    }
    const newest = notices.at(-1)?.seq;
    if (newest !== undefined && (lastNotice === null || newest > lastNotice)) lastNotice = newest;
    else if (lastNotice === null) lastNotice = 0;
  }

  function schedulePoll() {
    clearTimeout(pollTimer);
    if (stop.signal.aborted) return;          // unmounted while a poll was under way
    const me = session.user?.username;
    const waiting = control?.request && (control.request.by === me || control.request.to === me);
    pollTimer = setTimeout(pollControl, waiting ? CONTROL_POLL_WAITING_MS : CONTROL_POLL_MS);
  }

  async function pollControl() {
    try {
      control = await api.get("/api/control");
      session.setHolder(control.holder);
      toastNotices(control.notices);
      handover.show(control, session.user?.username, performance.now());
    } catch { /* the banner says the server is away; the next poll tries again */ }
    showControl();
    schedulePoll();
  }

  async function changeControl(path, body = undefined) {
    try {
      await api.post(path, body);
    } catch (error) {
      toast(error.message, "error");
    }
    await pollControl();
  }

  async function requestControl() {
    await changeControl("/api/control/request");
  }

  async function takeOver() {
    const from = session.holder;
    const reason = await askReason({
      title: `Take control over from ${from}?`,
      details: [`${from}'s motion is cancelled and the box holds where it is; pressure stays as it is.`,
        `${from} is told your reason; it is kept in the event log.`],
      confirm: "Take over",
    });
    if (reason === null) return;
    await changeControl("/api/control/claim?force=true", { reason });
  }

  async function resetTrips() {
    try {
      if (station.multi) await api.post("/api/station/reset");
      else await sendCommand("fault_reset");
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
      if (fresh.length) toast(`Limit tripped: ${fresh.join(", ")}`, "error", { key: `limit-${fresh.join("-")}` });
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
  const offStation = station.onChange(() => {
    loadBox();
    reset.title = station.multi ? `Reset the latched trips and the faults of every box (${station.ids.join(", ")})`
      : "Reset the latched trips and the fault";
  });
  window.addEventListener("lbcb-settings-changed", loadBox, { signal: stop.signal });
  loadBox();
  pollControl();
  tickTimer = setInterval(handover.tick, 1000);

  return {
    unmount() {
      offSamples();
      offConnection();
      offSession();
      offStation();
      stop.abort();
      clearTimeout(pollTimer);
      clearInterval(tickTimer);
      clear(root);
    },
  };
}
