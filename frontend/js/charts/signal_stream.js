// A telemetry subscription of its own (/ws/telemetry) for the charts: the signals they
// plot, at a rate the viewer chooses (the monitoring rate, independent of the control
// rate), seeded with the server's history, reconnected automatically (backoff ≤ 1 s).
// The server answers the first message {signals, rate_hz, history_s} with one
// {"type": "history", "values": {signal: [rows]}} and then {"type": "sample", "values"}.

import { socketUrl } from "../core/base.js";

const MAX_BACKOFF_MS = 1000;

export class SignalStream {
  /**
   * @param {object} options
   * @param {string[]} options.signals telemetry signal names
   * @param {number} options.rateHz samples per second asked (0.1-100)
   * @param {number} options.historyS seconds of history asked on (re)connection (0-60)
   * @param {(values: object) => void} options.onHistory columns of the ring history
   * @param {(values: object) => void} options.onSample one snapshot of the signals
   * @param {(connected: boolean) => void} [options.onConnection]
   */
  constructor({ signals, rateHz, historyS, onHistory, onSample, onConnection = () => {} }) {
    this.signals = signals;
    this.rateHz = rateHz;
    this.historyS = historyS;
    this.onHistory = onHistory;
    this.onSample = onSample;
    this.onConnection = onConnection;
    this.socket = null;
    this.timer = 0;
    this.backoffMs = 100;
    this.closed = false;
    this.open();
  }

  open() {
    const socket = new WebSocket(socketUrl("/ws/telemetry"));
    this.socket = socket;
    socket.onopen = () => {
      socket.send(JSON.stringify({ signals: this.signals, rate_hz: this.rateHz, history_s: this.historyS }));
    };
    socket.onmessage = (event) => {
      const message = JSON.parse(event.data);
      if (message.type === "history") {
        this.backoffMs = 100;
        this.onConnection(true);
        this.onHistory(message.values);
      } else if (message.type === "sample") {
        this.onSample(message.values);
      }
    };
    socket.onclose = () => {
      if (this.socket !== socket) return;
      this.socket = null;
      this.onConnection(false);
      if (!this.closed) {
        this.timer = setTimeout(() => this.open(), this.backoffMs);
        this.backoffMs = Math.min(2 * this.backoffMs, MAX_BACKOFF_MS);
      }
    };
  }

  /** Subscribe again at another rate (the history seeds the charts anew). */
  setRate(rateHz) {
    this.rateHz = rateHz;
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
    clearTimeout(this.timer);
    if (this.socket) {
      const socket = this.socket;
      this.socket = null;
      socket.close();
    }
  }
}
