"""TCP server for the binary protocol (DESIGN §7B; default port 8090).

The rules are the gateway's ``AccessPolicy`` (``access.py``), as for the text
server: clients from the allow-list only, at most ``max_connections`` at once
(more are closed on arrival), messages no longer than ``max_message_bytes``
(checked on the size header: ``8·dataSize``), the size header within
``open_timeout_s`` (a connection that sends none frees its slot), reads that wait
``idle_timeout_s`` at most and writes ``write_timeout_s`` (a silent client, or
one that stops reading, is closed and the box holds). The box behind admits one
remote controller at a time (``RemoteBox.open``, ``SingleController``). Every
socket has ``TCP_NODELAY`` and re-arms ``TCP_QUICKACK`` after each read:
``genericClient`` keeps Nagle on, and without prompt acknowledgement every
message pair stalls ~40 ms (DESIGN §10). A client that disconnects mid-step is
seen within ``step_watch.STEP_WATCH_PERIOD_S`` and the box holds at once; one whose
message cannot be carried out leaves the box holding too.

A station of several boxes: the mapping's ``box`` is the box every session's steps go to
(one element, one box); a mapping naming a box the station does not have refuses each
session, saying so. A session holds the whole station, as a text session does (one
remote coordinator), and a client gone or refused holds every box.

The protocol has no error message, and OpenSees's and OpenFresco's clients never
notice a closed connection (their socket read loops on it at full CPU). So a
session that is refused (remote control off or taken, no stiffness) or ended
(a step refused or not converged, a trial not finite) is not closed: the box
holds, control is released, and the connection stays *refused*: every request
that expects a reply is answered with ``dataSize`` NaN (the client's analysis
sees NaN at once), nothing moves, and it closes on DIE, a disconnect or the
idle timeout. The reason is in gateway.log and in the connection's ``refused``
entry of ``sessions()`` (``/api/health``). A size header the gateway cannot
answer (no ``dataSize`` within bounds) closes the connection.
"""

from __future__ import annotations

import itertools
import logging
import socket
import struct
import threading

import numpy as np

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_protocol import (DIE, GET_DAQ_RESPONSE, GET_MASS, HEADER_BYTES, HEADER_FORMAT,
                                             MAX_DATA_SIZE, BinarySession, SessionAborted, SessionEnded,
                                             parse_header)
from backend.gateway.remote_box import FIRST_BOX, RemoteRefused, on_box
from backend.gateway.step_watch import ClientGoneMidStep, WatchedBox

log = logging.getLogger(__name__)

DEFAULT_PORT = 8090


class _Disconnected(Exception):
    """The client closed its end (or the socket failed)."""


class BinaryServer:
    """Serve the binary protocol on ``host:port`` in background threads.

    Parameters
    ----------
    box : RemoteBox
        The gateway's way to the box, shared by all connections.
    mapping : Mapping
        Element basic DOFs ↔ control point.
    host : str
        Interface to bind (loopback by default).
    port : int
        TCP port; 0 picks a free one (``port`` holds it after ``start``).
    policy : AccessPolicy, optional
        Allow-list, message size, timeouts and connection count (defaults: ``AccessPolicy()``).
    boxes : tuple of str
        The station's box ids (``RemoteBox.boxes()``); one box A by default.
    """

    def __init__(self, box, mapping, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 policy: AccessPolicy | None = None, boxes: tuple[str, ...] = (FIRST_BOX,)):
        self.box = box
        self.mapping = mapping
        self.boxes = tuple(boxes)
        self.host = host
        self.port = port
        self.policy = policy or AccessPolicy()
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._connections: dict[str, dict] = {}
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._stopping = threading.Event()
        self.accepted = 0                          # connections accepted since start (refused ones too)

    def start(self) -> int:
        """Bind, listen and accept in a background thread; returns the port."""
        listener = socket.create_server((self.host, self.port), reuse_port=False)
        listener.settimeout(0.2)
        self._listener = listener
        self.port = listener.getsockname()[1]
        self._thread = threading.Thread(target=self._accept_loop, name="binary-gateway", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop accepting and close every connection (their boxes hold)."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        with self._lock:
            for entry in self._connections.values():
                _close(entry["socket"])

    def sessions(self) -> list[dict]:
        """The open connections: session id, client address, steps executed (for ``/api/health``)."""
        with self._lock:
            return [{"session": sid, "client": entry["client"], "protocol": "binary",
                     "steps": entry["session"].steps_executed if entry["session"] else 0,
                     **({"refused": entry["refused"]} if entry.get("refused") else {})}
                    for sid, entry in self._connections.items()]

    # -- internals ---------------------------------------------------------------
    def _accept_loop(self) -> None:
        with self._listener:
            while not self._stopping.is_set():
                try:
                    conn, address = self._listener.accept()
                except TimeoutError:
                    continue
                except OSError:
                    if self._stopping.is_set():
                        return
                    log.exception("binary gateway: accept failed")
                    self._stopping.wait(0.1)
                    continue
                with self._lock:
                    self.accepted += 1
                    full = len(self._connections) >= self.policy.max_connections
                if full or not self.policy.client_allowed(address[0]):
                    log.warning("binary gateway: %s refused: %s", address,
                                "too many connections" if full else "not on the allow-list")
                    _close(conn)
                    continue
                session_id = f"binary-{next(self._ids)}"
                with self._lock:
                    self._connections[session_id] = {"socket": conn, "client": f"{address[0]}:{address[1]}",
                                                     "session": None}
                threading.Thread(target=self._serve, args=(conn, address, session_id),
                                 name=session_id, daemon=True).start()

    def _serve(self, conn: socket.socket, address, session_id: str) -> None:
        client = f"{address[0]}:{address[1]}"
        opened = False
        raw_header = message = b""
        try:
            _tune(conn)
            conn.settimeout(self.policy.open_timeout_s)
            raw_header = _read_exactly(conn, HEADER_BYTES)
            header = self._checked_header(raw_header)
            if self.mapping.box not in self.boxes:
                raise SessionAborted(f"the mapping's box {self.mapping.box} is not in this station "
                                     f"(boxes: {', '.join(self.boxes)})")
            self.box.open(client, session_id)
            opened = True
            watched = WatchedBox(self.box, conn, session_id, "binary client disconnected mid-step")
            session = BinarySession(header, self.mapping, on_box(watched, self.mapping.box))
            with self._lock:
                self._connections[session_id]["session"] = session
            buffer = bytearray(header.message_bytes)
            while True:
                conn.settimeout(self.policy.idle_timeout_s)
                _read_into(conn, buffer)
                message = bytes(buffer)
                reply = session.handle(message)
                message = b""
                if reply is not None:
                    conn.settimeout(self.policy.write_timeout_s)
                    conn.sendall(reply)
        except SessionEnded:
            log.info("binary gateway: %s (%s) ended the session", session_id, client)
        except (SessionAborted, RemoteRefused) as error:
            reason = getattr(error, "reason", str(error))
            log.warning("binary gateway: %s (%s) refused: %s", session_id, client, reason)
            self._hold(opened, f"binary session closed: {reason}")
            if opened:
                opened = False
                self._release()
            self._answer_refused(conn, raw_header, message, session_id, reason)
        except TimeoutError:
            log.warning("binary gateway: %s (%s) timed out (idle, or not reading)", session_id, client)
            self._hold(opened, "binary client timed out")
        except ClientGoneMidStep:
            pass                                   # held when it went
        except (_Disconnected, OSError):
            log.warning("binary gateway: %s (%s) disconnected", session_id, client)
            self._hold(opened, "binary client disconnected")
        except Exception:                          # when unsure, hold: nothing unforeseen leaves the box moving
            log.exception("binary gateway: %s (%s) failed", session_id, client)
            self._hold(opened, "binary gateway error")
        finally:
            if opened:
                self._release()
            _close(conn)
            with self._lock:
                self._connections.pop(session_id, None)

    def _checked_header(self, raw: bytes):
        header = parse_header(raw, self.mapping.element_dofs)
        if header.message_bytes > self.policy.max_message_bytes:
            raise SessionAborted(f"size header: messages of {header.message_bytes} bytes, the gateway "
                                 f"accepts {self.policy.max_message_bytes} at most")
        return header

    def _answer_refused(self, conn: socket.socket, raw_header: bytes, message: bytes, session_id: str,
                        reason: str) -> None:
        """The refused connection: NaN to every request with a reply (``message`` first, the one
        refused), until DIE, a disconnect or the idle timeout (the module docstring says why);
        closed at once if its header gives no size to answer in."""
        data_size = _data_size(raw_header)
        if not 1 <= data_size <= MAX_DATA_SIZE or 8 * data_size > self.policy.max_message_bytes:
            return
        with self._lock:
            self._connections[session_id]["refused"] = reason[:256]
        buffer = bytearray(8 * data_size)
        nan = np.full(data_size, np.nan, dtype="<f8").tobytes()
        try:
            while True:
                if len(message) == len(buffer):
                    action = np.frombuffer(message, dtype="<f8", count=1)[0]
                    if action == DIE:
                        return
                    if GET_DAQ_RESPONSE <= action <= GET_MASS:
                        conn.settimeout(self.policy.write_timeout_s)
                        conn.sendall(nan)
                conn.settimeout(self.policy.idle_timeout_s)
                _read_into(conn, buffer)
                message = bytes(buffer)
        except (_Disconnected, OSError):
            return

    def _hold(self, opened: bool, reason: str) -> None:
        if not opened:
            return
        try:
            self.box.hold(reason)
        except RemoteRefused as refused:
            log.error("binary gateway: could not hold the box (%s): %s", reason, refused.reason)

    def _release(self) -> None:
        try:
            self.box.close()
        except RemoteRefused as refused:
            log.error("binary gateway: could not release remote control: %s", refused.reason)


def _data_size(raw_header: bytes) -> int:
    """The ``dataSize`` of a size header, 0 when there is none to read."""
    if len(raw_header) != HEADER_BYTES:
        return 0
    return struct.unpack(HEADER_FORMAT, raw_header)[-1]


def _tune(conn: socket.socket) -> None:
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    _quickack(conn)


def _quickack(conn: socket.socket) -> None:
    """Acknowledge at once (Linux; it falls back to delayed ACKs, so re-arm after each read)."""
    if hasattr(socket, "TCP_QUICKACK"):
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)


def _read_into(conn: socket.socket, buffer: bytearray) -> None:
    view = memoryview(buffer)
    got = 0
    while got < len(buffer):
        count = conn.recv_into(view[got:])
        if count == 0:
            raise _Disconnected()
        got += count
        _quickack(conn)


def _read_exactly(conn: socket.socket, size: int) -> bytes:
    buffer = bytearray(size)
    _read_into(conn, buffer)
    return bytes(buffer)


def _close(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    conn.close()
