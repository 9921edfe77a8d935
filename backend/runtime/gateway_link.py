"""The gateway's link to the backend: a Unix-domain socket served by backend threads.

The gateway process (``backend/gateway/``) drives the box only through this
link, never the worker. It replaces an HTTP request per call (uvicorn, its
event loop and threadpool: ~2.5 ms a call on loopback) by a line on a
persistent connection (~0.1 ms).

Where: a socket ``link.sock`` (mode 0600) in a directory of its own made for
this start (mode 0700, under the temporary directory: a socket path is at most
107 bytes), removed on stop. Only the backend's user can reach it.

Wire format, JSON lines, one request at a time per connection::

    gateway → backend   {"token": "<the per-start gateway token>"}       first line
    backend → gateway   {"linked": true}              (a wrong token: {"refused": …}, closed)
    gateway → backend   {"call": "step", "args": {"target": [...], "modes": [...]}}
    backend → gateway   {"result": {...}}  or  {"refused": "<reason>"}

The calls are the gateway's ``RemoteBox`` (``backend/gateway/remote_box.py``):
``open``, ``close``, ``check``, ``step``, ``measured``, ``stiffness``, ``hold``,
``sessions`` and ``boxes``, each carried out by ``backend.services.remote_control`` with
the same checks, roles and audit as any remote command (the gateway's identity,
the remote session and the client's address in every audit row). A refusal
means nothing moved.

A station of several boxes (``backend.runtime.station``): ``check``, ``step``,
``measured`` and ``stiffness`` name the box they address (``"box": "B"``; absent: box A),
carried out on that box's state (``station.view``); a box the station does not have is
refused. ``open`` and ``close`` are the station's one remote session, ``hold`` holds every
box, ``boxes`` answers the station's box ids. A line longer than :data:`MAX_LINE_BYTES`, or one that is
not a JSON object, closes that connection.

Remote control is never left held by a session that did not open: an ``open``
says how long the gateway waits for its answer (``timeout_s``) and is decided
within it less :data:`DECISION_MARGIN_S` or refused with nothing recorded; an
``open`` whose answer cannot be delivered (the gateway's connection broke) is
undone (:data:`UNDO`); and ``close`` names its session (``client``, ``session``),
releasing only that one's hold.
"""

from __future__ import annotations

import hmac
import json
import logging
import os
import shutil
import socket
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

from typing import Literal

from pydantic import BaseModel, Field, ValidationError

from backend.api.schemas import JsonObject
from backend.runtime.station import NoSuchBox, box_view
from backend.services import remote_control
from backend.services.remote_control import RemoteRefused

log = logging.getLogger(__name__)

#: Longest request line, bytes (a session report of 64 connections fits many times over).
MAX_LINE_BYTES = 256 * 1024
#: Connections served at once (the gateway keeps one per thread that calls at the same time).
MAX_CONNECTIONS = 16
#: How often the accepting thread looks whether the link is stopping, s.
ACCEPT_POLL_S = 0.2
SOCKET_NAME = "link.sock"
#: What an open's decision leaves of the gateway's wait for the answer to reach it, s.
DECISION_MARGIN_S = 0.1
#: Longest wait for an open's answer a gateway may announce, s.
MAX_OPEN_TIMEOUT_S = 60.0


class _Session(BaseModel):
    client: str = Field(max_length=128)
    session: str = Field(max_length=128)


class _Open(_Session):
    #: How long the gateway waits for the answer, s: the open is decided within it or refused.
    timeout_s: float = Field(gt=2 * DECISION_MARGIN_S, le=MAX_OPEN_TIMEOUT_S)


class _Box(BaseModel):
    #: The station's box the call addresses.
    box: Literal["A", "B", "C"] = "A"


class _Target(_Box):
    target: list[float] = Field(min_length=6, max_length=6)
    modes: list[str] = Field(min_length=6, max_length=6)


class _Hold(BaseModel):
    reason: str = Field(max_length=256)


class _Sessions(BaseModel):
    sessions: list[JsonObject] = Field(max_length=64)


class _Nothing(BaseModel):
    pass


def _open(state, args: _Open) -> dict:
    decide_by = time.monotonic() + args.timeout_s - DECISION_MARGIN_S
    with state.sessionmaker() as session:
        return remote_control.open_session(state, session, args.client, args.session, decide_by)


def _close(state, args: _Session) -> dict:
    with state.sessionmaker() as session:
        return remote_control.close_session(state, session, args.client, args.session)


def _undo_open(state, args: _Open, why: str) -> None:
    with state.sessionmaker() as session:
        remote_control.undo_open(state, session, args.client, args.session, why)


def _on_box(state, box_id: str):
    """The application state as box ``box_id`` of the station sees it (``station.view``);
    RemoteRefused, naming the station's boxes, when it has no such box."""
    try:
        return box_view(state, box_id)
    except NoSuchBox as exc:
        raise RemoteRefused(str(exc)) from None


def _check(state, args: _Target) -> dict:
    return remote_control.check_remote(_on_box(state, args.box), args.target, args.modes)


def _step(state, args: _Target) -> dict:
    return remote_control.run_step(_on_box(state, args.box), args.target, args.modes)


def _measured(state, args: _Box) -> dict:
    pose, loads, stiffness = remote_control.measured(_on_box(state, args.box))
    return {"measured": pose, "loads": loads, "stiffness": stiffness}


def _stiffness(state, args: _Box) -> dict:
    return {"stiffness": remote_control.stiffness(_on_box(state, args.box))}


def _box_ids(state) -> list[str]:
    station = getattr(state, "station", None)
    return ["A"] if station is None else list(station.ids)


def _hold(state, args: _Hold) -> dict:
    """Every box of the station holds (the remote session holds them all); each box's hold
    audited, with its box named when the station has several."""
    boxes = _box_ids(state)
    with state.sessionmaker() as session:
        for box_id in boxes:
            reason = args.reason if len(boxes) == 1 else f"{args.reason} (box {box_id})"
            remote_control.hold_remote(_on_box(state, box_id), session, reason)
    return {"holding": True}


def _boxes(state, args: _Nothing) -> dict:
    return {"boxes": _box_ids(state)}


def _sessions(state, args: _Sessions) -> dict:
    return remote_control.report_sessions(state, args.sessions)


#: call name -> (its arguments' schema, what carries it out)
CALLS: dict[str, tuple[type[BaseModel], Callable]] = {
    "open": (_Open, _open), "close": (_Session, _close), "check": (_Target, _check), "step": (_Target, _step),
    "measured": (_Box, _measured), "stiffness": (_Box, _stiffness), "hold": (_Hold, _hold),
    "sessions": (_Sessions, _sessions), "boxes": (_Nothing, _boxes)}
#: call name -> what undoes its result when the answer cannot be delivered (the gateway went away)
UNDO: dict[str, Callable] = {"open": _undo_open}


class GatewayLink:
    """The backend's end of the link: listens, checks the token, answers calls.

    Parameters
    ----------
    state
        The application's state (``app.state``): ``remote_control``, ``sessionmaker``,
        ``bridge``, ``telemetry``, ``worker_config``, ``hybrid_runs``.
    token : str
        The per-start gateway token a connection must present first.
    """

    def __init__(self, state, token: str):
        self.state, self.token = state, token
        self._directory: Path | None = None
        self._listener: socket.socket | None = None
        self._stopping = threading.Event()
        self._connections: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def path(self) -> Path:
        """The socket's path (once started)."""
        if self._directory is None:
            raise RuntimeError("the gateway link is not started")
        return self._directory / SOCKET_NAME

    def start(self) -> None:
        self._directory = Path(tempfile.mkdtemp(prefix="lbcb-om-gateway-"))      # mode 0700
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        listener.bind(str(self.path))
        os.chmod(self.path, 0o600)
        listener.listen(MAX_CONNECTIONS)
        listener.settimeout(ACCEPT_POLL_S)
        self._listener = listener
        self._thread = threading.Thread(target=self._accept, name="gateway-link", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop listening, end every connection, remove the socket's directory."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._listener is not None:
            self._listener.close()
        with self._lock:
            connections = list(self._connections)
        for connection in connections:
            _shut(connection)
        if self._directory is not None:
            shutil.rmtree(self._directory, ignore_errors=True)

    def _accept(self) -> None:
        while not self._stopping.is_set():
            try:
                connection, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                if not self._stopping.is_set():
                    log.exception("the gateway link stopped accepting")
                return
            connection.settimeout(None)
            with self._lock:
                full = len(self._connections) >= MAX_CONNECTIONS
                if not full:
                    self._connections.add(connection)
            if full:
                log.warning("gateway link: %d connections open already; one more refused", MAX_CONNECTIONS)
                connection.close()
                continue
            threading.Thread(target=self._serve, args=(connection,), name="gateway-link-connection",
                             daemon=True).start()

    def _serve(self, connection: socket.socket) -> None:
        try:
            with connection, connection.makefile("rb") as lines:
                if not self._authenticated(connection, lines):
                    return
                while (request := _read_request(lines)) is not None:
                    self._deliver(connection, request, *self._answer(request))
        except OSError:
            pass                                        # the gateway went away: nothing to answer
        finally:
            with self._lock:
                self._connections.discard(connection)

    def _authenticated(self, connection: socket.socket, lines) -> bool:
        hello = _read_request(lines)
        token = None if hello is None else hello.get("token")
        if isinstance(token, str) and hmac.compare_digest(token.encode(), self.token.encode()):
            _send(connection, {"linked": True})
            return True
        log.warning("gateway link: a connection without the gateway's token was closed")
        _send(connection, {"refused": "only the gateway process may use this link"})
        return False

    def _answer(self, request: dict) -> tuple[dict, BaseModel | None]:
        """The answer to ``request`` and its validated arguments (None when refused before)."""
        name = request.get("call")
        if name not in CALLS:
            return {"refused": f"unknown call {str(name)[:64]!r}"}, None
        schema, carry_out = CALLS[name]
        try:
            args = schema.model_validate(request.get("args", {}))
        except ValidationError as exc:
            return {"refused": f"bad arguments for {name}: {exc.errors()[0]['msg']}"}, None
        try:
            return {"result": carry_out(self.state, args)}, args
        except RemoteRefused as exc:
            return {"refused": str(exc)}, args
        except Exception as exc:  # noqa: BLE001 - one failed call is answered; the link stays up
            log.exception("gateway link: %s failed", name)
            return {"refused": f"{name} failed in the backend ({type(exc).__name__})"}, args

    def _deliver(self, connection: socket.socket, request: dict, answer: dict, args: BaseModel | None) -> None:
        """Send ``answer``; a result that cannot reach the gateway (its connection broke or
        timed out) is undone where it can be (:data:`UNDO`), then the OSError goes on."""
        try:
            try:
                _send(connection, answer)
            except ValueError:                          # NaN or Inf in a result: not valid JSON
                _send(connection, {"refused": f"{request['call']}: an answer that is not finite"})
        except OSError as exc:
            undo = UNDO.get(request["call"]) if "result" in answer else None
            if undo is not None:
                try:
                    undo(self.state, args, f"its answer could not be delivered ({exc})")
                except Exception:  # noqa: BLE001 - logged; the connection ends all the same
                    log.exception("gateway link: undoing an undelivered %s failed", request["call"])
            raise


def _read_request(lines) -> dict | None:
    """The next request, or None at the end of the connection or for a line that is too long
    or not a JSON object (the connection is then closed)."""
    line = lines.readline(MAX_LINE_BYTES + 1)
    if not line.endswith(b"\n"):
        if line:
            log.warning("gateway link: a request longer than %d bytes closed its connection", MAX_LINE_BYTES)
        return None
    try:
        request = json.loads(line)
    except ValueError:
        request = None
    if not isinstance(request, dict):
        log.warning("gateway link: a request that is not a JSON object closed its connection")
        return None
    return request


def _send(connection: socket.socket, answer: dict) -> None:
    connection.sendall(json.dumps(answer, allow_nan=False).encode() + b"\n")


def _shut(connection: socket.socket) -> None:
    try:
        connection.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
