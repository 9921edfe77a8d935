// Worker commands as JSON-RPC 2.0 over /ws/commands, falling back to REST
// (POST /api/commands/{method}) while the socket is not open. The backend answers one
// socket's requests in order, so `estop` has a socket of its own that carries nothing
// else: it never waits behind a slow command (the backend's e-stop path, backend/api/estop.py,
// does not queue either). Refusals throw ApiError with the HTTP status the REST route
// would have answered.

import { ApiError, api } from "./api.js";
import { socketUrl } from "./base.js";

const REPLY_TIMEOUT_MS = 15000;
const MIN_BACKOFF_MS = 100;
const MAX_BACKOFF_MS = 1000;
// JSON-RPC error code -> HTTP status (backend/api/errors.py, backend/api/websockets.py)
const RPC_STATUS = {
  "-32001": 403, "-32002": 409, "-32003": 409, "-32004": 503, "-32005": 401, "-32006": 404,
  "-32601": 404, "-32602": 422, "-32600": 400, "-32700": 400, "-32603": 500,
};

/** One /ws/commands socket, reopened automatically while started. */
class RpcSocket {
  constructor() {
    this.pending = new Map();
    this.socket = null;
    this.nextId = 1;
    this.running = false;
    this.retryTimer = 0;
    this.backoffMs = MIN_BACKOFF_MS;
  }

  get open() {
    return this.socket !== null && this.socket.readyState === WebSocket.OPEN;
  }

  start() {
    if (this.running) return;
    this.running = true;
    this.connect();
  }

  stop() {
    this.running = false;
    clearTimeout(this.retryTimer);
    const ws = this.socket;
    this.socket = null;
    ws?.close();
    this.failPending("logged out");
  }

  connect() {
    const ws = new WebSocket(socketUrl("/ws/commands"));
    this.socket = ws;
    ws.onopen = () => { this.backoffMs = MIN_BACKOFF_MS; };
    ws.onmessage = (event) => this.answer(event.data);
    ws.onclose = () => {
      if (this.socket !== ws) return;
      this.socket = null;
      this.failPending("the connection to the server was lost before the answer");
      if (!this.running) return;
      this.retryTimer = setTimeout(() => this.connect(), this.backoffMs);
      this.backoffMs = Math.min(MAX_BACKOFF_MS, this.backoffMs * 2);
    };
  }

  answer(text) {
    let reply;
    try { reply = JSON.parse(text); } catch { return; }
    const waiting = this.pending.get(reply.id);
    if (!waiting) return;
    this.pending.delete(reply.id);
    clearTimeout(waiting.timer);
    if (reply.error) {
      waiting.reject(new ApiError(RPC_STATUS[String(reply.error.code)] ?? 500, reply.error.message, reply.error));
    } else {
      waiting.resolve(reply.result);
    }
  }

  failPending(message) {
    for (const { reject, timer } of this.pending.values()) {
      clearTimeout(timer);
      reject(new ApiError(0, message));
    }
    this.pending.clear();
  }

  call(method, params) {
    const id = this.nextId++;
    return new Promise((resolve, reject) => {
      const timer = setTimeout(() => {
        this.pending.delete(id);
        reject(new ApiError(504, `no answer to ${method} within ${REPLY_TIMEOUT_MS / 1000} s`));
      }, REPLY_TIMEOUT_MS);
      this.pending.set(id, { resolve, reject, timer });
      this.socket.send(JSON.stringify({ jsonrpc: "2.0", id, method, params }));
    });
  }
}

const commands = new RpcSocket();
const estops = new RpcSocket();

/**
 * Send a worker command; resolves to the worker's result.
 * @param {string} method e.g. "estop", "pressure"
 * @param {object} [params]
 * @throws {ApiError}
 */
export async function sendCommand(method, params = {}) {
  const channel = method === "estop" ? estops : commands;
  if (channel.open) return channel.call(method, params);
  const reply = await api.post(`/api/commands/${encodeURIComponent(method)}`, params);
  return reply.result;
}

/** Open the sockets (after login) and keep them open. */
export function startCommands() {
  commands.start();
  estops.start();
}

/** Close them (logout). */
export function stopCommands() {
  commands.stop();
  estops.stop();
}
