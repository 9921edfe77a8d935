"""The worker's command channel: a Unix domain socket, JSON lines both ways.

Requests ``{"id": 7, "method": "move", "params": {...}}`` get one response
``{"id": 7, "result": ...}`` or ``{"id": 7, "error": {"code": ..., "message":
...}}``; the worker also pushes ``{"event": "...", "data": {...}}``. The socket
is the only way in: the worker opens no network port (DESIGN §2).

Reading happens on a thread per client, so that a slow or silent client never
stalls the loop. A message goes out on the sending thread itself when nothing is
queued before it and the kernel's buffer takes it whole at once (a non-blocking
send: a reply leaves in the tick that made it, with no hand-off to another
thread, which on the virtual clock waited for the GIL behind a loop running flat
out); otherwise it is queued for the client's writing thread, in order. Methods
named in ``immediate`` (e-stop, heartbeat) are
handled on the reading thread the moment they arrive, never queued behind
anything; every other request is queued for the loop, which calls
:meth:`CommandChannel.drain` once per tick.

A bad line never costs the connection: a line that is not JSON, not an object
or has no string ``method`` is answered with a ``bad-request`` error, and a
line over ``MAX_LINE`` bytes is read to its end, discarded and answered with
``too-large``; the answer carries the request's ``id`` when it can be read
(for an oversized line: from its first bytes), else ``null``.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass

from control_worker.processes import fifo_this_thread

log = logging.getLogger(__name__)

MAX_LINE = 1 << 20          # a request larger than 1 MiB is refused (and discarded)
_HEAD = 4096                # bytes of an oversized line searched for its id
_ID = re.compile(rb'"id"\s*:\s*(-?\d{1,18}|"[^"\\]{0,200}")')
OUTBOX = 10_000             # messages buffered per client before it is dropped


@dataclass
class Request:
    client: Client
    id: object
    method: str
    params: dict


class Client:
    """One connection: a reader thread feeding the channel, a writer thread draining its outbox."""

    def __init__(self, channel: CommandChannel, sock: socket.socket):
        self.channel, self.sock = channel, sock
        self.outbox: queue.Queue[bytes | None] = queue.Queue(OUTBOX)
        self.alive = True
        self._order = threading.Lock()      # a direct send never overtakes a queued message
        self._queued = 0                    # messages queued or being written by the writer
        threading.Thread(target=self._read, daemon=True, name="worker-channel-read").start()
        self._writer = threading.Thread(target=self._write, daemon=True, name="worker-channel-write")
        self._writer.start()

    def send(self, message: dict) -> None:
        """Send a message now if nothing waits before it and the socket takes it whole, else
        queue it (what a partial send left); a client that cannot keep up is disconnected,
        never waited for."""
        if not self.alive:
            return
        data = (json.dumps(message) + "\n").encode()
        with self._order:
            if not self._queued:
                try:
                    sent = self.sock.send(data, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    sent = 0
                except OSError:             # the connection is gone: its reader ends it too
                    self.close()
                    return
                if sent == len(data):
                    return
                data = data[sent:]
            try:
                self.outbox.put_nowait(data)
            except queue.Full:
                pass
            else:
                self._queued += 1
                return
        log.warning("dropping a command-channel client that stopped reading")
        self.close()

    def finish(self, timeout_s: float) -> None:
        """Let the writer send everything queued, then close."""
        if self.alive:
            try:
                self.outbox.put(None, timeout=timeout_s)
            except queue.Full:
                pass
            self._writer.join(timeout_s)
        self.close()

    def close(self) -> None:
        if self.alive:
            self.alive = False
            self.channel._forget(self)
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.outbox.put(None) if not self.outbox.full() else None

    def _adopt_priority(self, applied: int) -> int:
        """The channel's thread priority for the calling thread, if it changed
        (a client may connect before the worker's start-up sets it)."""
        wanted = self.channel.thread_priority
        if wanted != applied:
            fifo_this_thread(wanted)
        return wanted

    def _write(self) -> None:
        priority = 0
        while True:
            priority = self._adopt_priority(priority)        # an e-stop's reply goes out at once
            data = self.outbox.get()
            if data is None:
                break
            try:
                self.sock.sendall(data)
            except OSError:
                break
            with self._order:
                self._queued -= 1
        self.close()
        self.sock.close()

    def _read(self) -> None:
        buffer = b""
        skipping: bytes | None = None       # the head of an oversized line being discarded
        priority = 0
        try:
            while self.alive:
                priority = self._adopt_priority(priority)    # e-stop acts here, on arrival
                chunk = self.sock.recv(65536)
                if not chunk:
                    break
                if skipping is not None:
                    end = chunk.find(b"\n")
                    if end < 0:
                        continue                # still inside the oversized line
                    self._refuse_oversized(skipping)
                    skipping, chunk = None, chunk[end + 1:]
                buffer += chunk
                while b"\n" in buffer:
                    line, buffer = buffer.split(b"\n", 1)
                    if line.strip():
                        self.channel._receive(self, line)
                if len(buffer) > MAX_LINE:
                    skipping, buffer = buffer[:_HEAD], b""
        except OSError:
            pass
        self.close()

    def _refuse_oversized(self, head: bytes) -> None:
        found = _ID.search(head)
        request_id = json.loads(found.group(1)) if found else None
        log.warning("discarded a command line over %d bytes (id %r)", MAX_LINE, request_id)
        self.send({"id": request_id, "error": {"code": "too-large",
                                               "message": f"request line over {MAX_LINE} bytes: discarded"}})


class CommandChannel:
    """Listens on ``path``; one loop thread consumes the queued requests.

    Parameters
    ----------
    path : str
        Socket path (created with mode 0600; a stale socket file is replaced).
    immediate : dict of method -> callable(Request) -> result
        Handled on the reading thread as soon as they arrive.
    on_connect : callable(Client), optional
        Called for each new client (e.g. to redeliver unacknowledged steps).

    Attributes
    ----------
    thread_priority : int
        SCHED_FIFO priority of each client's reading and writing threads (0:
        normal scheduling). The e-stop is handled on the reading thread, so in
        real time this puts it ahead of everything of normal priority on the
        machine (the backend, its viewers, a flood of requests); set it below
        the loop's, which it then never preempts.
    """

    thread_priority = 0

    def __init__(self, path: str, immediate: dict[str, Callable[[Request], object]],
                 on_connect: Callable[[Client], None] | None = None):
        self.path = path
        self.immediate = immediate
        self.on_connect = on_connect
        self.requests: queue.SimpleQueue[Request] = queue.SimpleQueue()
        self._arrived = threading.Event()          # set when a request is queued for the loop
        self._clients: set[Client] = set()
        self._lock = threading.Lock()
        if os.path.exists(path):
            os.unlink(path)
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old_umask = os.umask(0o177)
        try:
            self._server.bind(path)
        finally:
            os.umask(old_umask)
        self._server.listen(16)
        self._open = True
        threading.Thread(target=self._accept, daemon=True, name="worker-channel-accept").start()

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def _accept(self) -> None:
        while self._open:
            try:
                sock, _ = self._server.accept()
            except OSError:
                return
            client = Client(self, sock)
            with self._lock:
                self._clients.add(client)
            if self.on_connect is not None:
                self.on_connect(client)

    def _forget(self, client: Client) -> None:
        with self._lock:
            self._clients.discard(client)

    def _receive(self, client: Client, line: bytes) -> None:
        message = None
        try:
            message = json.loads(line)
            if not isinstance(message, dict) or not isinstance(message.get("method"), str):
                raise ValueError("a request is an object with a string 'method'")
            params = message.get("params", {})
            if not isinstance(params, dict):
                raise ValueError("'params' must be an object")
        except (ValueError, RecursionError) as exc:
            request_id = message.get("id") if isinstance(message, dict) else None
            client.send({"id": request_id, "error": {"code": "bad-request", "message": str(exc)[:200]}})
            return
        request = Request(client, message.get("id"), message["method"], params)
        handler = self.immediate.get(request.method)
        if handler is None:
            self.requests.put(request)
            self._arrived.set()
            return
        try:
            self.reply(request, result=handler(request))
        except Exception as exc:  # noqa: BLE001 - every failure goes back to the caller
            self.reply(request, error=exc)

    def wait_for_requests(self, timeout_s: float) -> None:
        """Block (the GIL released) until a request is queued or ``timeout_s`` passed."""
        if self.requests.empty():
            self._arrived.wait(timeout_s)
        self._arrived.clear()

    def drain(self, limit: int = 16) -> list[Request]:
        """Up to ``limit`` queued requests, oldest first (never blocks)."""
        out = []
        requests = self.requests
        while len(out) < limit and not requests.empty():
            out.append(requests.get_nowait())      # one consumer: cannot be empty now
        return out

    @staticmethod
    def reply(request: Request, result: object = None, error: Exception | None = None) -> None:
        if error is None:
            request.client.send({"id": request.id, "result": result})
        else:
            code = getattr(error, "code", type(error).__name__)
            request.client.send({"id": request.id, "error": {"code": code, "message": str(error)}})

    def broadcast(self, event: str, data: dict) -> None:
        with self._lock:
            clients = list(self._clients)
        for client in clients:
            client.send({"event": event, "data": data})

    def close(self, flush_s: float = 1.0) -> None:
        """Stop listening; send what is queued (the reply to a shutdown), then hang up."""
        self._open = False
        try:
            self._server.close()
        finally:
            with self._lock:
                clients = list(self._clients)
            for client in clients:
                client.finish(flush_s)
            if os.path.exists(self.path):
                os.unlink(self.path)
