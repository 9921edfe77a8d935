"""A ``RemoteBox`` on a linear spring, for protocol tests (gateway contract).

``FakeRemoteBox`` implements the interface of ``backend.gateway.remote_box``
without a backend or a worker: the control point is tied to the ground by a
6×6 stiffness K (SI), a step puts each displacement-controlled DOF at its target
and solves K·u = F for the load-controlled ones, so mixed proposals land exactly.
It refuses what the real path refuses (not open, remote control off, e-stop,
a target outside its bands or not finite) and records every accepted step, so a
test can assert that a refused command moved nothing.
"""

from __future__ import annotations

import math
import socket
import threading

import numpy as np

from backend.gateway.remote_box import DOF_COUNT, MODES, RemoteRefused, StepResult

#: Diagonal stiffness of the default spring: 1 kN/mm laterally, 10 kN/mm axially,
#: 10 kN·m/rad in rotation (roughly the welded aluminium column of App. B.2).
DEFAULT_STIFFNESS = np.diag([1.0e6, 1.0e6, 1.0e7, 1.0e4, 1.0e4, 1.0e4])
#: Bands on the control point: ±25.4 mm, ±5° (the 1/5th box's tight defaults).
DEFAULT_POSE_LIMITS = (0.0254, 0.0254, 0.0254, math.radians(5), math.radians(5), math.radians(5))
#: Bands on the loads: ±8 kN, ±1 kN·m.
DEFAULT_LOAD_LIMITS = (8.0e3, 8.0e3, 8.0e3, 1.0e3, 1.0e3, 1.0e3)


class FakeRemoteBox:
    """A linear-spring box behind the ``RemoteBox`` interface.

    Parameters
    ----------
    stiffness : array_like, optional
        6×6 stiffness K of the spring (N/m, N·m/rad), default ``DEFAULT_STIFFNESS``.
    remote_enabled : bool
        Whether remote control is enabled (an operator's switch or ``--remote-control``).
    pose_limits, load_limits : sequence of float
        Symmetric bands (m, rad; N, N·m) a step's result must stay within.

    Attributes
    ----------
    steps : list of (list of float, list of str)
        Every step that moved the box: (target, modes).
    holds : list of str
        The reasons ``hold`` was called with.
    client, session : str or None
        Who holds remote control.
    """

    def __init__(self, stiffness=None, remote_enabled: bool = True,
                 pose_limits=DEFAULT_POSE_LIMITS, load_limits=DEFAULT_LOAD_LIMITS):
        self.k = np.array(DEFAULT_STIFFNESS if stiffness is None else stiffness, dtype=float)
        self.remote_enabled = remote_enabled
        self.pose_limits = np.array(pose_limits, dtype=float)
        self.load_limits = np.array(load_limits, dtype=float)
        self.pose = np.zeros(DOF_COUNT)
        self.steps: list[tuple[list[float], list[str]]] = []
        self.holds: list[str] = []
        self.client: str | None = None
        self.session: str | None = None
        self.estopped = False
        self.closed_sessions = 0
        self._lock = threading.Lock()

    # -- the RemoteBox interface -------------------------------------------------
    def open(self, client: str, session: str) -> None:
        """Claim remote control for ``client``; raises ``RemoteRefused`` when it is off
        or another session holds it."""
        with self._lock:
            if not self.remote_enabled:
                raise RemoteRefused("remote control is not enabled")
            if self.session is not None:
                raise RemoteRefused("another remote session holds control")
            self.client, self.session = client, session

    def check(self, target, modes) -> None:
        """Raise ``RemoteRefused`` when a step to ``target`` would be refused (nothing moves):
        not open, e-stopped, malformed or not finite, or a target outside its band
        (pose bands on displacement DOFs, load bands on load DOFs)."""
        with self._lock:
            self._check_may_move()
            values = self._checked_target(target, modes)
            loaded = np.array([mode == "load" for mode in modes])
            bands = np.where(loaded, self.load_limits, self.pose_limits)
            if np.any(np.abs(values) > bands):
                raise RemoteRefused("target outside the limits")

    def step(self, target, modes) -> StepResult:
        """Move to ``target`` (6 SI values) with ``modes`` per DOF and return the result.

        Raises ``RemoteRefused`` (nothing moved) when not open, e-stopped, the
        input is malformed or not finite, or the result leaves a band.
        """
        with self._lock:
            self._check_may_move()
            target = self._checked_target(target, modes)
            pose = self._solve(target, modes)
            loads = self.k @ pose
            if np.any(np.abs(pose) > self.pose_limits):
                raise RemoteRefused("target outside the Cartesian displacement limits")
            if np.any(np.abs(loads) > self.load_limits):
                raise RemoteRefused("target outside the load limits")
            self.pose = pose
            self.steps.append((list(map(float, target)), list(modes)))
            return StepResult(measured=pose.tolist(), loads=loads.tolist(), converged=True)

    def measured(self) -> tuple[list[float], list[float]]:
        """(control-point pose 6, loads 6), SI."""
        with self._lock:
            return self.pose.tolist(), (self.k @ self.pose).tolist()

    def stiffness(self) -> list[list[float]]:
        """The 6×6 stiffness (N/m, N·m/rad)."""
        return self.k.tolist()

    def hold(self, reason: str) -> None:
        """The box holds where it is (idle timeout, disconnect)."""
        with self._lock:
            self.holds.append(reason)

    def close(self) -> None:
        """Release remote control."""
        with self._lock:
            if self.session is not None:
                self.closed_sessions += 1
            self.client = self.session = None

    # -- what a test does to the box ---------------------------------------------
    def estop(self) -> None:
        """The local e-stop: every later step is refused."""
        with self._lock:
            self.estopped = True

    # -- internals ---------------------------------------------------------------
    def _check_may_move(self) -> None:
        if self.estopped:
            raise RemoteRefused("e-stop")
        if not self.remote_enabled:
            raise RemoteRefused("remote control is not enabled")
        if self.session is None:
            raise RemoteRefused("no remote session open")

    @staticmethod
    def _checked_target(target, modes) -> np.ndarray:
        if len(target) != DOF_COUNT or len(modes) != DOF_COUNT:
            raise RemoteRefused("a step needs 6 values and 6 modes")
        if any(mode not in MODES for mode in modes):
            raise RemoteRefused("modes are displacement or load")
        values = np.array(target, dtype=float)
        if not np.all(np.isfinite(values)):
            raise RemoteRefused("target not finite")
        return values

    def _solve(self, target: np.ndarray, modes) -> np.ndarray:
        """Displacement DOFs at their targets; load DOFs from K_ll·u_l = F_l − K_ld·u_d."""
        loaded = np.array([mode == "load" for mode in modes])
        pose = np.where(loaded, 0.0, target)
        if loaded.any():
            k_ll = self.k[np.ix_(loaded, loaded)]
            k_ld = self.k[np.ix_(loaded, ~loaded)]
            pose[loaded] = np.linalg.solve(k_ll, target[loaded] - k_ld @ target[~loaded])
        return pose


class RunningTextServer:
    """A ``TextServer`` in front of ``box`` (port 0: a free one).

    Use as a context manager; ``port`` is the bound port, ``server`` the server.
    """

    def __init__(self, box, policy=None):
        from backend.gateway.access import AccessPolicy, SingleController
        from backend.gateway.text_server import TextServer

        self.box = box
        self.server = TextServer(SingleController(box), policy or AccessPolicy(), port=0)

    def __enter__(self) -> "RunningTextServer":
        self.port = self.server.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.stop()

    def connect(self, timeout_s: float = 10.0) -> "LineClient":
        """A client connection to the server."""
        return LineClient(socket.create_connection(("127.0.0.1", self.port), timeout=timeout_s))


class LineClient:
    """A text-protocol client on a blocking socket: ``ask`` sends a line, returns the reply's tokens."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.buffer = b""

    def send(self, line: str, end: str = "\r\n") -> None:
        self.sock.sendall((line + end).encode())

    def read_line(self) -> str | None:
        """The next reply (without its end of line), or None once the server closed."""
        while b"\n" not in self.buffer:
            chunk = self.sock.recv(65536)
            if not chunk:
                return None
            self.buffer += chunk
        line, self.buffer = self.buffer.split(b"\n", 1)
        return line.decode().rstrip("\r")

    def ask(self, line: str, end: str = "\r\n") -> list[str]:
        self.send(line, end)
        reply = self.read_line()
        assert reply is not None, f"connection closed after {line!r}"
        return reply.split("\t")

    def close(self) -> None:
        self.sock.close()
