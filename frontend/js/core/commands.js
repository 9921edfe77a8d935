// Worker commands as JSON-RPC 2.0 over /ws/commands (the e-stop's fast path: the
// backend answers `estop` there without queueing), falling back to REST
// (POST /api/commands/{method}) while the socket is not open. Refusals throw ApiError
// with the HTTP status the REST route would have answered.

import { ApiError, api } from "./api.js";

const REPLY_TIMEOUT_MS = 15000;
const MIN_BACKOFF_MS = 100;
const MAX_BACKOFF_MS = 1000;
// JSON-RPC error code -> HTTP status (backend/api/errors.py, backend/api/websockets.py)
const RPC_STATUS = {
  "-32001": 403, "-32002": 409, "-32003": 409, "-32004": 503, "-32005": 401, "-32006": 404,
  "-32601": 404, "-32602": 422, "-32600": 400, "-32700": 400, "-32603": 500,
};

const pending = new Map();
let socket = null;
let ready = false;
let nextId = 1;
let running = false;
let retryTimer = 0;
let backoffMs = MIN_BACKOFF_MS;

function failPending(message) {
  for (const { reject, timer } of pending.values()) {
    clearTimeout(timer);
    reject(new ApiError(0, message));
  }
  pending.clear();
}

function open() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${scheme}//${location.host}/ws/commands`);
  socket = ws;
  ws.onopen = () => {
    ready = true;
    backoffMs = MIN_BACKOFF_MS;
  };
  ws.onmessage = (event) => {
    let reply;
    try { reply = JSON.parse(event.data); } catch { return; }
    const waiting = pending.get(reply.id);
    if (!waiting) return;
    pending.delete(reply.id);
    clearTimeout(waiting.timer);
    if (reply.error) {
      waiting.reject(new ApiError(RPC_STATUS[String(reply.error.code)] ?? 500, reply.error.message, reply.error));
    } else {
      waiting.resolve(reply.result);
    }
  };
  ws.onclose = () => {
    if (socket !== ws) return;
    socket = null;
    ready = false;
    failPending("the connection to the server was lost before the answer");
    if (!running) return;
    retryTimer = setTimeout(open, backoffMs);
    backoffMs = Math.min(MAX_BACKOFF_MS, backoffMs * 2);
  };
}

function viaSocket(method, params) {
  const id = nextId++;
  return new Promise((resolve, reject) => {
    const timer = setTimeout(() => {
      pending.delete(id);
      reject(new ApiError(504, `no answer to ${method} within ${REPLY_TIMEOUT_MS / 1000} s`));
    }, REPLY_TIMEOUT_MS);
    pending.set(id, { resolve, reject, timer });
    socket.send(JSON.stringify({ jsonrpc: "2.0", id, method, params }));
  });
}

/**
 * Send a worker command; resolves to the worker's result.
 * @param {string} method e.g. "estop", "pressure"
 * @param {object} [params]
 * @throws {ApiError}
 */
export async function sendCommand(method, params = {}) {
  if (ready && socket && socket.readyState === WebSocket.OPEN) return viaSocket(method, params);
  const reply = await api.post(`/api/commands/${encodeURIComponent(method)}`, params);
  return reply.result;
}

/** Open the commands socket (after login) and keep it open. */
export function startCommands() {
  if (running) return;
  running = true;
  open();
}

/** Close it (logout). */
export function stopCommands() {
  running = false;
  clearTimeout(retryTimer);
  if (socket) {
    const ws = socket;
    socket = null;
    ready = false;
    ws.close();
  }
  failPending("logged out");
}
