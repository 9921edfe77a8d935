// The telemetry websocket (/ws/telemetry) shared by the shell and the pages: every
// signal at 20 Hz, reconnected automatically (backoff ≤ 1 s) so a restarted backend is
// live again within seconds without a reload. A value older than STALE_AFTER_MS is stale.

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

const subscribers = new Set();
const connectionListeners = new Set();
let socket = null;
let retryTimer = 0;
let backoffMs = MIN_BACKOFF_MS;
let running = false;

function setConnected(connected) {
  if (live.connected === connected) return;
  live.connected = connected;
  connectionListeners.forEach((cb) => cb(connected));
}

function open() {
  const ws = new WebSocket(socketUrl("/ws/telemetry"));
  socket = ws;
  ws.onopen = () => ws.send(JSON.stringify({ signals: SIGNALS, rate_hz: RATE_HZ, history_s: 0 }));
  ws.onmessage = (event) => {
    let message;
    try { message = JSON.parse(event.data); } catch { return; }
    if (message.type === "sample") {
      live.latest = message.values;
      live.watchers = message.watchers ?? live.watchers;
      live.receivedAt = performance.now();
      backoffMs = MIN_BACKOFF_MS;
      setConnected(true);
    }
    subscribers.forEach((cb) => {
      try { cb(message); } catch (error) { console.error("a telemetry subscriber failed", error); }
    });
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

export const live = {
  /** The last sample's values ({signal: value}, SI units), or null. */
  latest: null,
  /** How many telemetry sockets the server has open (people watching). */
  watchers: 0,
  /** performance.now() of the last sample. */
  receivedAt: 0,
  connected: false,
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
  start() {
    if (running) return;
    running = true;
    backoffMs = MIN_BACKOFF_MS;
    open();
  },
  stop() {
    running = false;
    clearTimeout(retryTimer);
    if (socket) {
      const ws = socket;
      socket = null;
      ws.close();
    }
    live.latest = null;
    setConnected(false);
  },
};
