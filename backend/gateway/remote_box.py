"""The gateway's one way to the box: the backend's internal interface.

Both protocols (text and binary) drive the box through a ``RemoteBox``: six
control-point DOFs in SI units (m, rad, N, N·m) in the order
``[x, y, z, rx, ry, rz]``, each in ``"displacement"`` or ``"load"`` control::

    open(client, session)    claim remote control, or RemoteRefused
    check(target, modes)     RemoteRefused if a step there would be refused (nothing moves)
    step(target, modes)      -> StepResult once ended; RemoteRefused (nothing moved)
    measured()               -> (pose 6, loads 6)
    stiffness()              -> 6x6 (the mixed-mode controller's Broyden Jacobian)
    hold(reason)             the box holds (idle timeout, a client gone mid-step)
    close()                  release remote control (the session this gateway opened, only that one)

A station of several boxes (``backend.runtime.station``) is one ``RemoteBox``: one remote
session holds the whole station (one coordinator), ``hold`` holds every box, and the box
calls (``check``, ``step``, ``measured``, ``stiffness``) take the box they address as the
keyword ``box`` (a station box id; absent: box A, the one box of a station of one).
:func:`on_box` gives one box of it as a ``RemoteBox`` of its own; ``boxes()`` names the
station's boxes.
"""

from __future__ import annotations

import json
import logging
import socket
import threading
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

DOF_COUNT = 6
MODES = ("displacement", "load")
#: Longest answer read from the backend, bytes.
MAX_ANSWER_BYTES = 1024 * 1024


class RemoteRefused(Exception):
    """A remote command the box did not carry out; nothing moved.

    Parameters
    ----------
    reason : str
        Why, in a few words, as the protocols put it in their refusal.
    """

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


class NoAnswer(RemoteRefused):
    """The backend did not answer in time, or the link broke: what the call did there is not known."""


@dataclass(frozen=True)
class StepResult:
    """What a converged (or held) step left.

    Attributes
    ----------
    measured : list of float
        Control-point pose, 6 values (m, rad).
    loads : list of float
        Control-point loads, 6 values (N, N·m).
    converged : bool
        Whether the step converged within its tolerances.
    stiffness : list of list of float or None
        The stiffness Jacobian at the step's end, 6x6 (SI), when the box gave it with
        the step (the backend does): None, and ``stiffness()`` is asked.
    averaged : bool
        Whether ``measured`` and ``loads`` are the step's hold averages (Eq. 5.6: what the
        archive holds for it); False: the readings of the tick it ended at (a step ended
        early has no hold).
    """

    measured: list[float]
    loads: list[float]
    converged: bool
    stiffness: list[list[float]] | None = None
    averaged: bool = False


#: A station's box ids (``control_worker.station.config.BOX_IDS``, not imported: it would bring
#: the worker's whole configuration into the gateway process, seconds of its start).
BOX_IDS = ("A", "B", "C")
#: The box a ``RemoteBox``'s box calls address when they name none.
FIRST_BOX = BOX_IDS[0]
#: The calls of a ``RemoteBox`` that address one box of the station (they take ``box``).
BOX_CALLS = ("check", "step", "measured", "stiffness")


class BoxOfStation:
    """One box of a station's ``RemoteBox``: its box calls address ``box_id``; everything else
    (``open``, ``close``, ``hold``: the one session and the station's hold) is the station's."""

    def __init__(self, station, box_id: str):
        self.station, self.box_id = station, box_id

    def check(self, target, modes) -> None:
        self.station.check(target, modes, box=self.box_id)

    def step(self, target, modes) -> StepResult:
        return self.station.step(target, modes, box=self.box_id)

    def measured(self) -> tuple[list[float], list[float]]:
        return self.station.measured(box=self.box_id)

    def stiffness(self) -> list[list[float]]:
        return self.station.stiffness(box=self.box_id)

    def __getattr__(self, attribute):
        return getattr(self.station, attribute)


def on_box(station, box_id: str):
    """Box ``box_id`` of ``station`` (a ``RemoteBox``) as a ``RemoteBox`` of its own: the station
    itself for box A (its box calls address A when they name no box), else a :class:`BoxOfStation`."""
    return station if box_id == FIRST_BOX else BoxOfStation(station, box_id)


def _box_args(box: str) -> dict:
    """The link arguments that name the box a call addresses (none for box A: the one-box call)."""
    return {} if box == FIRST_BOX else {"box": box}


class BackendRemoteBox:
    """The real ``RemoteBox``: the backend's gateway link (``backend/runtime/gateway_link.py``,
    a Unix-domain socket, JSON lines) under the gateway's identity (its per-start token).

    The backend checks the limits, sends the worker commands the gateway's role
    allows, waits for the step to end and audits each command with the session
    and the client's address. A refusal is ``RemoteRefused``; so is a backend
    that does not answer (that connection is dropped, the call never resent).

    Connections are kept and reused, one per call under way: calls from several
    threads at once (a step, a hold from the thread that watches its client, the
    session report) each have their own.

    Parameters
    ----------
    link_path : Path
        The backend's link socket.
    token : str
        The gateway token the backend issued for this start.
    step_timeout_s : float
        Longest wait for a step's answer, s.
    link_timeout_s : float
        Longest wait for any other call's answer (and a new connection's greeting), s; an
        ``open`` tells the backend, which decides within it or refuses.
    """

    def __init__(self, link_path: Path, token: str, step_timeout_s: float = 660.0, link_timeout_s: float = 10.0):
        self.link_path = Path(link_path)
        self.token = token
        self.step_timeout_s = step_timeout_s
        self.link_timeout_s = link_timeout_s
        self._idle: list[_Connection] = []
        self._lock = threading.Lock()
        self._opened: tuple[str, str] | None = None     # (client, session) this gateway opened
        self._abandoning: threading.Thread | None = None    # the close of an unanswered open

    def open(self, client: str, session: str) -> None:
        """Claim remote control for ``session``. An open left unanswered (:class:`NoAnswer`) is
        abandoned: a close of that session alone follows, on a thread of its own, so that a
        hold the backend recorded after all is released and the refusal goes out at once. The
        next open waits for that close first (it would otherwise release a retry's hold)."""
        abandoning = self._abandoning
        if abandoning is not None:
            abandoning.join(self.link_timeout_s)
        try:
            self._call("open", {"client": client, "session": session, "timeout_s": self.link_timeout_s})
        except NoAnswer:
            self._abandoning = threading.Thread(target=self._abandon, args=(client, session),
                                                name="gateway-abandon-open", daemon=True)
            self._abandoning.start()
            raise
        self._opened = (client, session)

    def _abandon(self, client: str, session: str) -> None:
        try:
            self._call("close", {"client": client, "session": session})
        except RemoteRefused as exc:
            log.warning("the unanswered open of session %s from %s could not be abandoned: %s",
                        session, client, exc.reason)

    def check(self, target, modes, box: str = FIRST_BOX) -> None:
        self._call("check", {"target": list(map(float, target)), "modes": list(modes), **_box_args(box)})

    def step(self, target, modes, box: str = FIRST_BOX) -> StepResult:
        answer = self._call("step", {"target": list(map(float, target)), "modes": list(modes), **_box_args(box)},
                            timeout_s=self.step_timeout_s)
        return StepResult(measured=answer["measured"], loads=answer["loads"], converged=answer["converged"],
                          stiffness=answer.get("stiffness"), averaged=bool(answer.get("averaged")))

    def measured(self, box: str = FIRST_BOX) -> tuple[list[float], list[float]]:
        answer = self._call("measured", _box_args(box))
        return answer["measured"], answer["loads"]

    def stiffness(self, box: str = FIRST_BOX) -> list[list[float]]:
        return self._call("stiffness", _box_args(box))["stiffness"]

    def hold(self, reason: str) -> None:
        """Every box of the station holds."""
        self._call("hold", {"reason": reason[:256]})

    def boxes(self) -> list[str]:
        """The station's box ids, in order (``["A"]`` for one box)."""
        boxes = self._call("boxes", {})["boxes"]
        if not isinstance(boxes, list) or not boxes or any(box not in BOX_IDS for box in boxes):
            raise RemoteRefused(f"the backend named boxes {boxes!r}, not station box ids")
        return boxes

    def close(self) -> None:
        """Release the remote control this gateway opened (that session's alone)."""
        opened, self._opened = self._opened, None
        if opened is not None:
            self._call("close", {"client": opened[0], "session": opened[1]})

    def report_sessions(self, sessions: list[dict]) -> dict:
        """Tell the backend which connections are open (for ``/api/health``)."""
        return self._call("sessions", {"sessions": sessions[:64]}, timeout_s=5.0)

    def _call(self, name: str, args: dict, timeout_s: float | None = None) -> dict:
        request = json.dumps({"call": name, "args": args}, allow_nan=False).encode() + b"\n"
        connection = None
        try:
            connection = self._take()
            answer = connection.ask(request, self.link_timeout_s if timeout_s is None else timeout_s)
        except (OSError, ValueError) as exc:
            if connection is not None:
                connection.close()
            raise NoAnswer(f"the backend did not answer ({exc})") from None
        with self._lock:
            self._idle.append(connection)
        if "refused" in answer:
            raise RemoteRefused(str(answer["refused"]))
        if not isinstance(answer.get("result"), dict):
            raise RemoteRefused(f"the backend's answer to {name} has no result")
        return answer["result"]

    def _take(self) -> _Connection:
        """An idle connection, or a new one (authenticated by the token)."""
        with self._lock:
            if self._idle:
                return self._idle.pop()
        connection = _Connection(self.link_path, self.link_timeout_s)
        try:
            hello = connection.ask(json.dumps({"token": self.token}).encode() + b"\n", self.link_timeout_s)
        except (OSError, ValueError):
            connection.close()
            raise
        if not hello.get("linked"):
            connection.close()
            raise RemoteRefused(str(hello.get("refused", "the backend refused the link")))
        return connection


class _Connection:
    """One connection of the link: a request line out, its answer line back."""

    def __init__(self, path: Path, timeout_s: float):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self.sock.settimeout(timeout_s)
            self.sock.connect(str(path))
        except OSError:
            self.sock.close()
            raise
        self.lines = self.sock.makefile("rb")

    def ask(self, request: bytes, timeout_s: float) -> dict:
        """Send ``request`` and read its answer (ValueError: not a JSON object or too long;
        OSError: the connection broke or the answer took longer than ``timeout_s``)."""
        self.sock.settimeout(timeout_s)
        self.sock.sendall(request)
        line = self.lines.readline(MAX_ANSWER_BYTES + 1)
        if not line.endswith(b"\n"):
            raise ConnectionError("the link closed" if not line else "an answer too long")
        answer = json.loads(line)
        if not isinstance(answer, dict):
            raise ValueError("an answer that is not a JSON object")
        return answer

    def close(self) -> None:
        self.lines.close()
        self.sock.close()
