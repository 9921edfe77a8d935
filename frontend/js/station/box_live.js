// One box's telemetry for a page that shows a box other than A (/ws/telemetry?box=B): the
// shell's signals at the shell's rate, with the part of core/live.js's interface the control
// panels use (latest, subscribe, onConnection, isStale), reconnected automatically
// (backoff ≤ 1 s), closed with the page. Box A's pages use the shell's own live.

import { socketUrl } from "../core/base.js";
import { RATE_HZ, SIGNALS, STALE_AFTER_MS } from "../core/live.js";

const MIN_BACKOFF_MS = 100;
const MAX_BACKOFF_MS = 1000;

/**
 * The telemetry of box `box`.
 * @param {string} box "B" or "C"
 * @param {object} [options]
 * @param {() => void} [options.onSessionEnded] the server closed the socket for want of a session
 * @returns {{box: string, latest: object|null, connected: boolean, isStale(): boolean,
 *   subscribe(cb): () => void, onConnection(cb): () => void, close(): void}}
 */
export function boxLive(box, { onSessionEnded = () => {} } = {}) {
  const subscribers = new Set();
  const connectionListeners = new Set();
  let socket = null;
  let retryTimer = 0;
  let backoffMs = MIN_BACKOFF_MS;
  let closed = false;
  let receivedAt = 0;

  const feed = {
    box,
    latest: null,
    connected: false,
    isStale: () => !feed.connected || performance.now() - receivedAt > STALE_AFTER_MS,
    subscribe(callback) {
      subscribers.add(callback);
      return () => subscribers.delete(callback);
    },
    onConnection(callback) {
      connectionListeners.add(callback);
      return () => connectionListeners.delete(callback);
    },
    close() {
      closed = true;
      clearTimeout(retryTimer);
      const ws = socket;
      socket = null;
      ws?.close();
      subscribers.clear();
      connectionListeners.clear();
    },
  };

  function setConnected(connected) {
    if (feed.connected === connected) return;
    feed.connected = connected;
    connectionListeners.forEach((cb) => cb(connected));
  }

  function deliver(message) {
    if (message.type === "sample") {
      feed.latest = message.values;
      receivedAt = performance.now();
      backoffMs = MIN_BACKOFF_MS;
      setConnected(true);
    }
    subscribers.forEach((cb) => {
      try { cb(message); } catch (error) { console.error(`a box ${box} telemetry subscriber failed`, error); }
    });
  }

  function open() {
    const ws = new WebSocket(socketUrl(`/ws/telemetry?box=${encodeURIComponent(box)}`));
    socket = ws;
    ws.onopen = () => ws.send(JSON.stringify({ signals: SIGNALS, rate_hz: RATE_HZ, history_s: 0 }));
    ws.onmessage = (event) => {
      if (socket !== ws) return;
      let message;
      try { message = JSON.parse(event.data); } catch { return; }
      deliver(message);
    };
    ws.onclose = (event) => {
      if (socket !== ws) return;
      socket = null;
      setConnected(false);
      if (closed) return;
      if (event.code === 1008) onSessionEnded();
      retryTimer = setTimeout(open, backoffMs);
      backoffMs = Math.min(MAX_BACKOFF_MS, backoffMs * 2);
    };
  }

  open();
  return feed;
}
