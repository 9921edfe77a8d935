// The telemetry websocket (/ws/telemetry) shared by the shell and the pages: every
// signal at 20 Hz, reconnected automatically (backoff ≤ 1 s) so a restarted backend is
// live again within seconds without a reload. A value older than STALE_AFTER_MS is stale.
// A page with a stream of its own at 20 Hz or more (the Monitor) carries these signals
// instead (live.lend): one socket at the rate set, not that rate plus this one.
// On every (re)connection the backend's boot id and the worker's pid are read from
// /api/health: a change, or the worker's time going back in the samples, is a restart,
// told to the onRestart listeners (the restart banner, the charts' streams).

import { api } from "./api.js";
import { socketUrl } from "./base.js";

export const SIGNALS = [
  "time", "wall_time", "step", "substep", "iteration", "phase", "actuator_command", "stroke", "force",
  "servo_error", "cartesian_target", "cartesian_command", "measured_displacement", "measured_load",
  "stiffness", "limit_state", "pressure_state", "period_s", "compute_s", "lateness_s", "overruns",
  "late_ticks", "max_lateness_s",
];
export const RATE_HZ = 20;
export const STALE_AFTER_MS = 1000;
const MIN_BACKOFF_MS = 100;
const MAX_BACKOFF_MS = 1000;
const POLICY_VIOLATION = 1008;       // the server closes with it when the session is not valid
const SWITCH_GRACE_MS = 2000;        // samples may cross this long after the source changed

const subscribers = new Set();
const connectionListeners = new Set();
const restartListeners = new Set();
let lastTime = null;         // the worker's clock in the last sample (s)
let timeJumped = false;      // it went back since the last identity read
let reading = Promise.resolve();
let socket = null;
let retryTimer = 0;
let backoffMs = MIN_BACKOFF_MS;
let running = false;
let lender = null;           // the page stream carrying the shell's signals now (live.lend), or null
let switchedAt = -Infinity;  // performance.now() when the source of the samples last changed

function setConnected(connected) {
  if (live.connected === connected) return;
  live.connected = connected;
  connectionListeners.forEach((cb) => cb(connected));
  if (connected) readBoot();
}

function tellRestart(restart) {
  restartListeners.forEach((cb) => {
    try { cb(restart); } catch (error) { console.error("a restart listener failed", error); }
  });
}

/** Read the backend's and the worker's identity (one read at a time, in order); a change from
 * the last one seen, or the worker's time gone back meanwhile, is told once as a restart. */
function readBoot() {
  reading = reading.then(compareBoot);
}

async function compareBoot() {
  let boot;
  try {
    boot = (await api.get("/api/health")).boot;
  } catch {
    return;                  // the server is away again: the next connection reads it
  }
  if (!boot || !running) return;
  const before = live.boot;
  live.boot = boot;
  const timeBase = timeJumped;
  timeJumped = false;
  const backend = before !== null && before.backend.id !== boot.backend.id;
  const worker = timeBase || (before !== null && before.worker.pid !== boot.worker.pid);
  if (backend || worker) tellRestart({ backend, worker, timeBase, boot });
}

/** The worker's clock went back: its time base started again (a new worker). */
function watchTime(values) {
  const t = values.time;
  if (typeof t !== "number") return;
  const jumped = lastTime !== null && t < lastTime;
  lastTime = t;
  if (jumped) {
    timeJumped = true;
    readBoot();
  }
}

/** Whether a sample is one overtaken while the source changed (the shell's socket and a
 * page's stream answer at their own pace, so their samples may cross for a moment): dropped,
 * neither shown nor taken for a worker whose clock started again. */
function overtaken(values) {
  return performance.now() - switchedAt < SWITCH_GRACE_MS && typeof values?.time === "number"
    && lastTime !== null && values.time < lastTime;
}

/** A telemetry message, from the shell's socket or from the page's stream it is lent to. */
function deliver(message) {
  if (message.type === "sample" && overtaken(message.values)) return;
  if (message.type === "sample") {
    live.latest = message.values;
    live.watchers = message.watchers ?? live.watchers;
    live.receivedAt = performance.now();
    backoffMs = MIN_BACKOFF_MS;
    watchTime(message.values);
    setConnected(true);
  }
  subscribers.forEach((cb) => {
    try { cb(message); } catch (error) { console.error("a telemetry subscriber failed", error); }
  });
}

function open() {
  if (lender !== null) return;           // a page's stream carries the shell's signals
  const ws = new WebSocket(socketUrl("/ws/telemetry"));
  socket = ws;
  ws.onopen = () => ws.send(JSON.stringify({ signals: SIGNALS, rate_hz: RATE_HZ, history_s: 0 }));
  ws.onmessage = (event) => {
    if (socket !== ws) return;             // closed for a page's stream: what was in flight
    let message;
    try { message = JSON.parse(event.data); } catch { return; }
    deliver(message);
  };
  ws.onclose = (event) => {
    if (socket !== ws) return;
    socket = null;
    setConnected(false);
    if (!running) return;
    if (event.code === POLICY_VIOLATION) live.onSessionEnded();
    retryTimer = setTimeout(open, backoffMs);
    backoffMs = Math.min(MAX_BACKOFF_MS, backoffMs * 2);
  };
}

function closeOwnSocket() {
  clearTimeout(retryTimer);
  if (socket) {
    const ws = socket;
    socket = null;
    ws.close();
  }
}

export const live = {
  /** The last sample's values ({signal: value}, SI units), or null. */
  latest: null,
  /** How many telemetry sockets the server has open (people watching). */
  watchers: 0,
  /** performance.now() of the last sample. */
  receivedAt: 0,
  connected: false,
  /** The last /api/health `boot` read ({backend: {id, started_at, uptime_s}, worker: {pid, ...},
   * interrupted_runs}), or null before the first connection. */
  boot: null,
  /** Called when the server closes the socket for want of a valid session (the shell sets it). */
  onSessionEnded: () => {},
  /** Whether the last sample is older than STALE_AFTER_MS (or there is none). */
  isStale() {
    return !live.connected || performance.now() - live.receivedAt > STALE_AFTER_MS;
  },
  /** `callback(message)` for every telemetry message; returns an unsubscribe function. */
  subscribe(callback) {
    subscribers.add(callback);
    return () => subscribers.delete(callback);
  },
  /** `callback(connected)` on every change; returns an unsubscribe function. */
  onConnection(callback) {
    connectionListeners.add(callback);
    return () => connectionListeners.delete(callback);
  },
  /** `callback({backend, worker, timeBase, boot})` when a restart is seen (backend: its boot id
   * changed; worker: its pid changed or its time went back, timeBase: the latter); returns an
   * unsubscribe function. */
  onRestart(callback) {
    restartListeners.add(callback);
    return () => restartListeners.delete(callback);
  },
  /**
   * Let a page's own telemetry stream carry the shell's signals (every one of SIGNALS, at
   * RATE_HZ or faster): the shell's socket closes meanwhile, so the browser gets one stream
   * at the rate the operator set instead of that rate plus the shell's 20 Hz. The stream
   * calls `feed(message)` for each sample, `connection(connected, closeCode)` on each change,
   * and `release()` once it no longer carries them (unmounted, or a slower rate chosen): the
   * shell's socket opens again.
   * @returns {{feed(message: object): void, connection(connected: boolean, code?: number): void, release(): void}}
   */
  lend() {
    const handle = {
      feed(message) { if (lender === handle && message.type !== "history") deliver(message); },
      connection(connected, code) {
        if (lender !== handle) return;
        if (!connected) setConnected(false);
        if (!connected && code === POLICY_VIOLATION && running) live.onSessionEnded();
      },
      release() {
        if (lender !== handle) return;
        lender = null;
        switchedAt = performance.now();
        if (running) open();
      },
    };
    lender?.release();
    closeOwnSocket();
    lender = handle;
    switchedAt = performance.now();
    return handle;
  },
  start() {
    if (running) return;
    running = true;
    backoffMs = MIN_BACKOFF_MS;
    open();
  },
  stop() {
    running = false;
    lender = null;
    closeOwnSocket();
    live.latest = null;
    live.boot = null;
    lastTime = null;
    timeJumped = false;
    setConnected(false);
  },
};
