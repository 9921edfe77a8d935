// A telemetry subscription of its own (/ws/telemetry) for the charts: the signals they
// plot, at a rate the viewer chooses (the monitoring rate, independent of the control
// rate), seeded with the server's history, reconnected automatically (backoff ≤ 1 s).
// The server answers the first message {signals, rate_hz, history_s} with one
// {"type": "history", "values": {signal: [rows]}} and then {"type": "sample", "values"}.
// A restart is told (onRestart) before any row of the new time base is delivered: when the
// worker's "time" goes back (in the history or a sample), or when live.js sees the backend's
// or the worker's identity change; then the stream subscribes again for a history of the new
// time base only. The charts' stores and extremes are cleared there, so old and new never mix.

import { socketUrl } from "../core/base.js";
import { live, RATE_HZ, SIGNALS } from "../core/live.js";

const MAX_BACKOFF_MS = 1000;
const RESTART_SEEN_MS = 10000;   // a time base already reset this recently needs no second reset

export class SignalStream {
  /**
   * @param {object} options
   * @param {string[]} options.signals telemetry signal names
   * @param {number} options.rateHz samples per second asked (0.1-100)
   * @param {number} options.historyS seconds of history asked on (re)connection (0-60)
   * @param {(values: object) => void} options.onHistory columns of the ring history
   * @param {(values: object) => void} options.onSample one snapshot of the signals
   * @param {(connected: boolean) => void} [options.onConnection]
   * @param {() => void} [options.onRestart] the time base started again: forget what was kept
   * @param {boolean} [options.carryShell] at RATE_HZ or faster, carry the shell's signals too
   *   and feed them to live.js, whose own socket then closes (one stream at the rate set)
   * @param {string} [options.box] the station's box ("A", the default, "B" or "C")
   */
  constructor({ signals, rateHz, historyS, onHistory, onSample, onConnection = () => {}, onRestart = () => {},
    carryShell = false, box = "A" }) {
    this.ownSignals = signals;
    this.path = box === "A" ? "/ws/telemetry" : `/ws/telemetry?box=${encodeURIComponent(box)}`;
    this.carryShell = carryShell;
    this.lent = null;            // live.lend()'s handle while this stream carries the shell's signals
    this.rateHz = rateHz;
    this.historyS = historyS;
    this.onHistory = onHistory;
    this.onSample = onSample;
    this.onConnection = onConnection;
    this.onRestart = onRestart;
    this.socket = null;
    this.timer = 0;
    this.backoffMs = 100;
    this.closed = false;
    this.lastTime = null;        // the newest "time" delivered (s)
    this.restarts = 0;           // time bases left behind
    this.restartedAt = -Infinity;
    this.offRestart = live.onRestart((restart) => {
      if (performance.now() - this.restartedAt < RESTART_SEEN_MS) return;
      if (!restart.backend && !restart.worker) return;
      this.restarted();
      this.restart();
    });
    this.open();
  }

  /** Forget the time base: the next rows start a new one. */
  restarted() {
    this.lastTime = null;
    this.restarts += 1;
    this.restartedAt = performance.now();
    this.onRestart();
  }

  /** Tell a restart if `newest` (the newest time about to be delivered: a sample's, or a
   * history's last row) is before the newest delivered so far. A history reaches back before
   * the last sample on every reconnection or change of rate: only its end tells. */
  checkTime(newest) {
    if (typeof newest !== "number") return;
    if (this.lastTime !== null && newest < this.lastTime) this.restarted();
    this.lastTime = newest;
  }

  /** Whether this stream carries the shell's signals at its rate. */
  get carrying() {
    return this.carryShell && this.rateHz >= RATE_HZ;
  }

  /** The signals subscribed: the page's, and the shell's when carrying them. */
  get signals() {
    return this.carrying ? [...new Set([...this.ownSignals, ...SIGNALS])] : this.ownSignals;
  }

  /** Give the shell its own socket back (a slower rate, or closed). */
  releaseShell() {
    const lent = this.lent;
    this.lent = null;
    lent?.release();
  }

  open() {
    const socket = new WebSocket(socketUrl(this.path));
    this.socket = socket;
    socket.onopen = () => {
      socket.send(JSON.stringify({ signals: this.signals, rate_hz: this.rateHz, history_s: this.historyS }));
    };
    socket.onmessage = (event) => {
      if (this.socket !== socket) return;        // a socket left behind (a change of rate)
      const message = JSON.parse(event.data);
      if (message.type === "history") {
        this.backoffMs = 100;
        this.onConnection(true);
        const times = message.values?.time;
        if (Array.isArray(times) && times.length) this.checkTime(times[times.length - 1]);
        this.onHistory(message.values);
      } else if (message.type === "sample") {
        this.checkTime(message.values?.time);
        this.onSample(message.values);
        if (this.carrying && this.lent === null) this.lent = live.lend();   // once this stream delivers
        this.lent?.feed(message);
      }
    };
    socket.onclose = (event) => {
      if (this.socket !== socket) return;
      this.socket = null;
      this.onConnection(false);
      this.lent?.connection(false, event.code);
      if (!this.closed) {
        this.timer = setTimeout(() => this.open(), this.backoffMs);
        this.backoffMs = Math.min(2 * this.backoffMs, MAX_BACKOFF_MS);
      }
    };
  }

  /** Subscribe again at another rate (the history seeds the charts anew). */
  setRate(rateHz) {
    this.rateHz = rateHz;
    if (!this.carrying) this.releaseShell();
    this.restart();
  }

  restart() {
    const socket = this.socket;
    this.socket = null;
    if (socket) socket.close();
    clearTimeout(this.timer);
    if (!this.closed) this.open();
  }

  close() {
    this.closed = true;
    this.releaseShell();
    this.offRestart();
    clearTimeout(this.timer);
    if (this.socket) {
      const socket = this.socket;
      this.socket = null;
      socket.close();
    }
  }
}
