"""The text protocol's TCP server (DESIGN §7A): a thread per connection.

One ``TextSession`` per connection, on the connection's own thread: a line is
read, handled and answered there, with no hand-off (an event loop and a thread
pool between the socket and the box cost ~0.3 ms a command). A step (execute)
runs on a thread of its own while the connection's thread watches the client
(``step_watch.WatchedBox``): one that disconnects mid-step leaves the box holding
(``hold``) and its session released. A line longer than the policy's maximum is
answered NOK and the connection closed; no line within the idle timeout holds the
box and ends the session; a connection that has not opened a session within the
policy's open timeout is answered NOK and closed (its slot freed: idle sockets
cannot lock a coordinator out for the idle timeout); a client that stops reading
is dropped once a reply has waited ``write_timeout_s``.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from backend.gateway.access import AccessPolicy
from backend.gateway.remote_box import FIRST_BOX
from backend.gateway.step_watch import ClientGoneMidStep, WatchedBox
from backend.gateway.text_protocol import TextSession, nok

log = logging.getLogger(__name__)

SEND_BUFFER_BYTES = 64 * 1024
#: How often the accepting thread looks whether the server is stopping, s.
ACCEPT_POLL_S = 0.2


class _TooLong(Exception):
    """A line longer than the policy's maximum."""


class _Lines:
    """Lines from a blocking socket, each at most ``max_bytes`` with its end of line."""

    def __init__(self, conn: socket.socket, max_bytes: int):
        self.conn, self.max_bytes, self.buffer = conn, max_bytes, b""

    def read(self, timeout_s: float) -> str | None:
        """The next line (with its end), or None at the end of the connection (a line without
        its end is dropped). Raises TimeoutError after ``timeout_s`` s without one, _TooLong."""
        deadline = time.monotonic() + timeout_s
        while (end := self.buffer.find(b"\n")) < 0:
            if len(self.buffer) > self.max_bytes:
                raise _TooLong()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError()
            self.conn.settimeout(remaining)
            chunk = self.conn.recv(65536)
            if not chunk:
                return None
            self.buffer += chunk
        if end + 1 > self.max_bytes:
            raise _TooLong()
        line, self.buffer = self.buffer[:end + 1], self.buffer[end + 1:]
        return line.decode("ascii", errors="replace")


class TextServer:
    """Serves the text protocol on ``host:port`` in front of ``box``, in background threads.

    Parameters
    ----------
    box : RemoteBox
        Shared by every connection (wrap it in ``access.SingleController``).
    policy : AccessPolicy
        Allow-list, API key, sizes and timeouts.
    host : str
        Address to listen on (loopback by default).
    port : int
        TCP port; 0 picks a free one (``port`` holds it after ``start``).
    boxes : tuple of str
        The station's box ids (``RemoteBox.boxes()``): the control points a session addresses
        (``text_protocol``); one box A by default.
    """

    def __init__(self, box, policy: AccessPolicy, host: str = "127.0.0.1", port: int = 6347,
                 boxes: tuple[str, ...] = (FIRST_BOX,)):
        self.box, self.policy, self.host, self.port = box, policy, host, port
        self.boxes = tuple(boxes)
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._connections: dict[int, tuple[TextSession, float]] = {}
        self._sockets: set[socket.socket] = set()
        self._handlers: set[threading.Thread] = set()

    def start(self) -> int:
        """Listen and accept in a background thread; the bound port."""
        listener = socket.create_server((self.host, self.port))
        listener.settimeout(ACCEPT_POLL_S)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._thread = threading.Thread(target=self._accept_loop, name="text-gateway", daemon=True)
        self._thread.start()
        return self.port

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop listening and drop every connection (their sessions end: the box holds)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._listener is not None:
            self._listener.close()
        with self._lock:
            sockets, handlers = list(self._sockets), list(self._handlers)
        for conn in sockets:
            _shut(conn)
        for handler in handlers:
            handler.join(timeout_s)

    def sessions(self) -> list[dict]:
        """The open connections: client address, session id (None before open-session), age (s)."""
        now = time.monotonic()
        with self._lock:
            connections = list(self._connections.values())
        return [{"protocol": "text", "client": session.client, "session": session.session,
                 "connected_s": round(now - since, 1)} for session, since in connections]

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                conn, peer = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if not self._stopping.is_set():
                    log.exception("text gateway: accepting failed")
                return
            handler = threading.Thread(target=self._serve, args=(conn, peer), name="text-gateway-connection",
                                       daemon=True)
            with self._lock:
                self._sockets.add(conn)
                self._handlers.add(handler)
            handler.start()

    def _serve(self, conn: socket.socket, peer) -> None:
        client = f"{peer[0]}:{peer[1]}"
        try:
            # A small kernel send buffer: a client that stops reading backs the replies
            # up after ~64 KiB, so the write timeout finds it instead of megabytes queueing.
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if not self.policy.client_allowed(str(peer[0])):
                log.warning("text gateway: %s refused (not in the allow-list)", client)
                self._reply(conn, nok("-", "client address not allowed"))
            elif len(self._connections) >= self.policy.max_connections:
                self._reply(conn, nok("-", f"at most {self.policy.max_connections} connections"))
            else:
                session = TextSession(WatchedBox(self.box, conn, client, "remote client disconnected mid-step"),
                                      client, self.policy, self.boxes)
                self._converse(session, conn)
        except OSError as exc:
            log.info("text gateway: %s dropped (%s)", client, type(exc).__name__)
        finally:
            _shut(conn)
            conn.close()
            with self._lock:
                self._sockets.discard(conn)
                self._handlers.discard(threading.current_thread())

    def _converse(self, session: TextSession, conn: socket.socket) -> None:
        key = id(session)
        with self._lock:
            self._connections[key] = (session, time.monotonic())
        lines = _Lines(conn, self.policy.max_message_bytes)
        open_by = time.monotonic() + self.policy.open_timeout_s
        try:
            while not session.closed:
                opening = session.session is None
                try:
                    line = lines.read(open_by - time.monotonic() if opening else self.policy.idle_timeout_s)
                except TimeoutError:
                    self._timed_out(session, conn, opening)
                    return
                except _TooLong:
                    self._reply(conn, nok("-", f"message longer than {self.policy.max_message_bytes} "
                                               "bytes; connection closed"))
                    return
                if line is None:
                    return
                try:
                    reply = session.handle(line)
                except ClientGoneMidStep:
                    return                          # held when it went
                self._reply(conn, reply)
        finally:
            with self._lock:
                self._connections.pop(key, None)
            session.end("remote client disconnected")

    def _timed_out(self, session: TextSession, conn: socket.socket, opening: bool) -> None:
        """No session opened within the open timeout, or no line within the idle timeout."""
        if opening:
            self._reply(conn, nok("-", f"no session opened within {self.policy.open_timeout_s:g} s; "
                                       "connection closed"))
            return
        session.end("idle timeout")
        self._reply(conn, nok("-", "idle timeout: the box holds, session closed"))

    def _reply(self, conn: socket.socket, line: str) -> None:
        conn.settimeout(self.policy.write_timeout_s)
        conn.sendall(line.encode("ascii", errors="replace") + b"\r\n")


def _shut(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
