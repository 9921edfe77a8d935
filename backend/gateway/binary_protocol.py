"""The OpenSees/OpenFresco binary protocol (DESIGN §7B, §10), without sockets.

What OpenSees's ``genericClient`` element and OpenFresco's ECGenericTCP speak:
raw little-endian TCP, no framing. First an 11-int32 size header
``[ctrlDisp, ctrlVel, ctrlAccel, ctrlForce, ctrlTime, daqDisp, daqVel,
daqAccel, daqForce, daqTime, dataSize]``, then messages of ``dataSize``
float64 with the action in slot 0. A setTrialResponse (3) carries, from slot 1,
the element's trial displacement, velocity, acceleration, force and time
(``ctrl*`` values each). Only actions 6-15 are answered, with ``dataSize``
float64 holding the values from slot 0 (matrices column-major).

``BinarySession`` turns the messages into ``RemoteBox`` calls through a
``Mapping``. A trial is executed (one converged ramp-hold step) when something
needs the box at it: an execute (4), a commitState (5), or a request of
measured values (6, 7, 10); a trial equal to the one last executed (OpenSees
repeats it with a new time before committing) does not move the box again.
The element's zero is the control point's pose when the session opened, so
opening a session never moves the box. The tangent stiffness is asked for twice
a step; the box's Jacobian is read once after each step (from the step's answer
when it carries one). With the mapping's ``force`` ``corrected`` (the default)
the force and displacement answered are those at the trial (Eq. 2.11 with that
Jacobian, ``mapping.at_target``); with ``measured``, the measurement. Any
message that cannot be carried out (unknown action, non-finite trial, a step the
box refused) ends the session with ``SessionAborted``: the box holds and the
server answers that connection as refused (NaN, ``binary_server``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from backend.gateway.mapping import MAX_ELEMENT_DOFS, Mapping, MappingError, at_target
from backend.gateway.remote_box import RemoteRefused

HEADER_FORMAT = "<11i"
HEADER_BYTES = struct.calcsize(HEADER_FORMAT)
#: The largest ``dataSize`` accepted (float64 per message): 64 DOFs' N² = 4096.
MAX_DATA_SIZE = MAX_ELEMENT_DOFS * MAX_ELEMENT_DOFS

SET_TRIAL_RESPONSE = 3
EXECUTE = 4
COMMIT_STATE = 5
GET_DAQ_RESPONSE = 6
GET_DISP, GET_VEL, GET_ACCEL, GET_FORCE, GET_TIME = 7, 8, 9, 10, 11
GET_INITIAL_STIFF, GET_TANGENT_STIFF, GET_DAMP, GET_MASS = 12, 13, 14, 15
DIE = 99
ACTIONS = frozenset({SET_TRIAL_RESPONSE, EXECUTE, COMMIT_STATE, GET_DAQ_RESPONSE, GET_DISP, GET_VEL,
                     GET_ACCEL, GET_FORCE, GET_TIME, GET_INITIAL_STIFF, GET_TANGENT_STIFF, GET_DAMP,
                     GET_MASS, DIE})


class SessionAborted(Exception):
    """The session cannot go on: close the connection, the box holds. ``str()`` says why."""


class SessionEnded(Exception):
    """The client sent DIE (99): the session ended normally."""


@dataclass(frozen=True)
class SizeHeader:
    """The 11-int32 size header: how many values of each kind a message carries.

    Attributes
    ----------
    ctrl_disp, ctrl_vel, ctrl_accel, ctrl_force, ctrl_time : int
        Values of each kind in a setTrialResponse, after the action.
    daq_disp, daq_vel, daq_accel, daq_force, daq_time : int
        Values of each kind in a getDaqResponse reply, in that order.
    data_size : int
        float64 per message, both ways.
    """

    ctrl_disp: int
    ctrl_vel: int
    ctrl_accel: int
    ctrl_force: int
    ctrl_time: int
    daq_disp: int
    daq_vel: int
    daq_accel: int
    daq_force: int
    daq_time: int
    data_size: int

    @property
    def message_bytes(self) -> int:
        """Bytes in every message after the header."""
        return 8 * self.data_size


def parse_header(raw: bytes, element_dofs: int) -> SizeHeader:
    """Decode and check a size header against the mapped element's DOF count.

    Raises ``SessionAborted`` (with the reason) for a header the gateway does not
    serve: a DOF count other than the mapping's, force commands, sizes the
    messages cannot hold, or a ``dataSize`` above ``MAX_DATA_SIZE``.
    """
    if len(raw) != HEADER_BYTES:
        raise SessionAborted(f"size header: {len(raw)} bytes, expected {HEADER_BYTES}")
    header = SizeHeader(*struct.unpack(HEADER_FORMAT, raw))
    n = element_dofs
    if not 1 <= header.data_size <= MAX_DATA_SIZE:
        raise SessionAborted(f"size header: dataSize {header.data_size} outside 1-{MAX_DATA_SIZE}")
    if header.ctrl_disp != n:
        raise SessionAborted(f"size header: {header.ctrl_disp} trial displacements, the mapping has {n} element DOFs")
    if header.ctrl_force != 0:
        raise SessionAborted("size header: force commands are not served (hold loads with the mapping)")
    for name in ("ctrl_vel", "ctrl_accel", "daq_disp", "daq_vel", "daq_accel", "daq_force"):
        if getattr(header, name) not in (0, n):
            raise SessionAborted(f"size header: {name} must be 0 or {n}")
    for name in ("ctrl_time", "daq_time"):
        if getattr(header, name) not in (0, 1):
            raise SessionAborted(f"size header: {name} must be 0 or 1")
    ctrl = 1 + header.ctrl_disp + header.ctrl_vel + header.ctrl_accel + header.ctrl_time
    daq = header.daq_disp + header.daq_vel + header.daq_accel + header.daq_force + header.daq_time
    if header.data_size < max(ctrl, daq, n):
        raise SessionAborted(f"size header: dataSize {header.data_size} cannot hold a trial ({ctrl}) "
                             f"or a reply ({max(daq, n)})")
    return header


class BinarySession:
    """One client's session: messages in, replies out, steps on the box.

    Parameters
    ----------
    header : SizeHeader
        The client's checked size header.
    mapping : Mapping
        Element basic DOFs ↔ control point.
    box : RemoteBox
        An opened remote box.
    """

    def __init__(self, header: SizeHeader, mapping: Mapping, box):
        self.header = header
        self.mapping = mapping
        self.box = box
        self.steps_executed = 0
        pose, loads = box.measured()
        self._origin = np.array(pose, dtype=float)
        self._loads = np.array(loads, dtype=float)
        self._pose = self._origin.copy()
        self._jacobian = np.array(box.stiffness(), dtype=float)
        self._initial_stiffness = mapping.element_stiffness(self._jacobian)
        n = mapping.element_dofs
        self._executed = np.zeros(n)
        self._trial = np.zeros(n)
        self._pending = False
        self._time = 0.0
        self._reply = np.zeros(header.data_size)

    def handle(self, message: bytes) -> bytes | None:
        """Carry out one message; return the reply's bytes, or None when the action has none.

        Raises ``SessionAborted`` when it cannot be carried out (nothing moved for
        it) and ``SessionEnded`` on DIE.
        """
        if len(message) != self.header.message_bytes:
            raise SessionAborted(f"message of {len(message)} bytes, expected {self.header.message_bytes}")
        data = np.frombuffer(message, dtype="<f8")
        action = data[0]
        if not np.isfinite(action) or action != int(action) or int(action) not in ACTIONS:
            raise SessionAborted(f"unknown action {action!r}")
        action = int(action)
        if action == SET_TRIAL_RESPONSE:
            self._set_trial(data)
            return None
        if action in (EXECUTE, COMMIT_STATE):
            self._execute_pending()
            return None
        if action == DIE:
            raise SessionEnded()
        if action in (GET_DAQ_RESPONSE, GET_DISP, GET_FORCE):
            self._execute_pending()
        return self._encode(self._values(action))

    # -- internals ---------------------------------------------------------------
    def _set_trial(self, data: np.ndarray) -> None:
        h = self.header
        used = data[1:1 + h.ctrl_disp + h.ctrl_vel + h.ctrl_accel + h.ctrl_time]
        if not np.all(np.isfinite(used)):
            raise SessionAborted("trial response not finite")
        self._trial = data[1:1 + h.ctrl_disp].copy()
        if h.ctrl_time:
            self._time = float(used[-1])
        self._pending = not np.array_equal(self._trial, self._executed)

    def _execute_pending(self) -> None:
        if not self._pending:
            return
        target = self.mapping.control_target(self._trial, origin=self._origin)
        try:
            result = self.box.step(target, self.mapping.modes)
        except RemoteRefused as refused:
            raise SessionAborted(f"step refused: {refused.reason}") from refused
        if not result.converged:
            raise SessionAborted("step did not converge")
        # A step updates the Jacobian (Broyden, Eq. 5.9): the one the step ended with, else asked for.
        self._jacobian = None if result.stiffness is None else np.array(result.stiffness, dtype=float)
        self._pose, self._loads = self._answered(target, result)
        self._executed = self._trial.copy()
        self._pending = False
        self.steps_executed += 1

    def _answered(self, target: list[float], result) -> tuple[np.ndarray, np.ndarray]:
        """The control-point pose and loads the element is answered for a step (``mapping.force``)."""
        if self.mapping.force == "measured":
            return np.array(result.measured, dtype=float), np.array(result.loads, dtype=float)
        try:
            return at_target(target, self.mapping.modes, result.measured, result.loads, self._step_jacobian())
        except MappingError as error:
            raise SessionAborted(f"the force at the trial: {error}") from error

    def _step_jacobian(self) -> np.ndarray:
        """The 6×6 Jacobian after the last step: the step's, else asked for once."""
        if self._jacobian is None:
            self._jacobian = np.array(self.box.stiffness(), dtype=float)
        return self._jacobian

    def _values(self, action: int) -> np.ndarray:
        n = self.mapping.element_dofs
        if action == GET_DISP:
            return self._displacement()
        if action in (GET_VEL, GET_ACCEL):
            return np.zeros(n)                      # quasi-static: at rest after the hold
        if action == GET_FORCE:
            return self.mapping.element_force(self._loads)
        if action == GET_TIME:
            return np.array([self._time])
        if action == GET_INITIAL_STIFF:
            return self._matrix(self._initial_stiffness)
        if action == GET_TANGENT_STIFF:
            return self._matrix(self.mapping.element_stiffness(self._step_jacobian()))
        if action in (GET_DAMP, GET_MASS):
            return self._matrix(np.zeros((n, n)))   # the specimen's own are in the measured force
        return self._daq()

    def _displacement(self) -> np.ndarray:
        return self.mapping.element_displacement(self._pose - self._origin)

    def _daq(self) -> np.ndarray:
        h = self.header
        parts = [self._displacement()[:h.daq_disp], np.zeros(h.daq_vel + h.daq_accel),
                 self.mapping.element_force(self._loads)[:h.daq_force], np.full(h.daq_time, self._time)]
        return np.concatenate(parts)

    def _matrix(self, matrix: np.ndarray) -> np.ndarray:
        values = np.asarray(matrix, dtype=float).ravel(order="F")
        if values.size > self.header.data_size:
            raise SessionAborted(f"a {matrix.shape[0]}×{matrix.shape[1]} matrix does not fit dataSize "
                                 f"{self.header.data_size}")
        return values

    def _encode(self, values: np.ndarray) -> bytes:
        self._reply[:] = 0.0
        self._reply[:values.size] = values
        return self._reply.astype("<f8", copy=False).tobytes()
