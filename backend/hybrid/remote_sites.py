"""Remote experimental sites: another ``lbcb-om serve`` driven as a client (multi-site).

A hybrid model's experimental substructure can live on another station: its
``site`` is ``{"kind": "text" | "binary", "host": ..., "port": ..., "api_key": ...}``
and the coordinator speaks that station's gateway protocol, as UI-SimCor or
OpenSees would (DESIGN §7). Both classes are ``ExperimentalSite``\\ s
(``backend.hybrid.experimental``): ``step(target, modes)``, ``stiffness()``,
``close()``, in SI units over the six control-point DOFs ``[x, y, z, rx, ry, rz]``.

- :class:`TextProtocolSite` (DESIGN §7A, ``--gateway-port``): ``open-session``,
  then per step ``propose`` with all six DOFs (``displacement``/``rotation`` in
  displacement control, ``force``/``moment`` on the DOFs held in load control),
  ``execute`` (answered once the step converged) and ``get-control-point``;
  ``close-session``. Targets are the remote box's absolute control-point pose. A
  NOK answer raises ``RemoteRefused`` with the gateway's reason, and nothing
  moved. The text protocol reports no stiffness: give the substructure's
  ``initial_stiffness`` in the model (or ``stiffness`` here).
- :class:`BinaryProtocolSite` (DESIGN §7B, ``--openfresco-port``): the site is a
  ``genericClient``-like element whose six basic DOFs are the control-point
  DOFs, so the remote gateway's ``--openfresco-map`` must be the identity over
  six DOFs (``{"element_dofs": 6, "transform": {"x": [1,0,0,0,0,0], ...}}``,
  scale factors 1), and the DOFs a step holds in load control must be its
  ``held_loads``: the binary protocol sends displacements only, so the held
  values are the remote map's (a step's load targets are not sent, and the
  client cannot see the remote map to check it). Displacements are relative to the
  control-point pose when the session opened (the element's zero: a box at
  rest there is at its zero). A step is setTrialResponse (3), getDaqResponse
  (6, which executes it and answers the measured displacement and force) and
  commitState (5). The binary protocol carries no reason: a step the remote
  gateway refuses ends the session (the box holds; the gateway closes it, or
  answers it NaN until DIE) and raises ``RemoteRefused``; the site sends DIE and
  is closed from then on.
"""

from __future__ import annotations

import math
import socket
import struct
from itertools import count

import numpy as np

from backend.gateway.binary_protocol import (COMMIT_STATE, DIE, GET_DAQ_RESPONSE, GET_TANGENT_STIFF,
                                             HEADER_FORMAT, SET_TRIAL_RESPONSE)
from backend.gateway.remote_box import DOF_COUNT, MODES, RemoteRefused, StepResult
from backend.gateway.text_protocol import AXES, CONTROL_POINT_ORDER, QUANTITIES, format_value

#: The station's box, as the text protocol addresses it.
TEXT_ADDRESS = "MDL-00-01"
#: Longest wait for an answer, s: a step is a ramp, its convergence and a hold.
DEFAULT_TIMEOUT_S = 120.0
#: (mode, 0 for translations / 1 for rotations) -> the text protocol's quantity.
_QUANTITY = {(mode, offset // 3): name for name, (offset, mode) in QUANTITIES.items()}
_AXIS_NAMES = {index: name for name, index in AXES.items()}
#: The binary size header of a six-DOF element: trial displacements in; displacements
#: and forces out; 36 float64 per message (a 6×6 stiffness).
_BINARY_HEADER = (DOF_COUNT, 0, 0, 0, 0, DOF_COUNT, 0, 0, DOF_COUNT, 0, DOF_COUNT * DOF_COUNT)
#: Why a binary session ended: the gateway closed it, or answers it NaN (it does until DIE).
_BINARY_SESSION_ENDED = ("the binary gateway ended the session (the remote box holds): a step it refused or could "
                         "not carry out, remote control off or taken, or a map that is not the identity over six "
                         "DOFs")


def _checked(target, modes) -> tuple[list[float], list[str]]:
    """Six finite target values and six known modes, or ``ValueError``."""
    values = [float(v) for v in target]
    modes = [str(m) for m in modes]
    if len(values) != DOF_COUNT or not all(math.isfinite(v) for v in values):
        raise ValueError(f"a target is {DOF_COUNT} finite numbers")
    if len(modes) != DOF_COUNT or any(m not in MODES for m in modes):
        raise ValueError(f"modes are {DOF_COUNT} of {', '.join(MODES)}")
    return values, modes


class TextProtocolSite:
    """A remote box through the gateway's text protocol (an ``ExperimentalSite``).

    Parameters
    ----------
    host, port : str, int
        The remote gateway's text port (``lbcb-om serve --gateway-port``).
    api_key : str, optional
        The gateway's API key, when it has one.
    timeout_s : float
        Longest wait for any answer, s (a step's ``execute`` included).
    stiffness : array_like, shape (6, 6), optional
        What :meth:`stiffness` answers (the text protocol has no stiffness query).

    Raises
    ------
    RemoteRefused
        The gateway cannot be reached or refused the session (its reason).
    """

    def __init__(self, host: str, port: int, api_key: str | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S, stiffness=None):
        self._stiffness = None if stiffness is None else _six_by_six(stiffness)
        self._ids = count(1)
        self._buffer = b""
        self._session = f"hybrid-{id(self):x}"
        self._sock = _connect(host, port, timeout_s, "text")
        self.closed = False
        try:
            self._ask("open-session", self._session, *(() if api_key is None else (api_key,)))
        except BaseException:
            self._drop()
            raise

    def step(self, target, modes) -> StepResult:
        """Propose and execute one step; the measured pose and loads once it converged.

        Parameters
        ----------
        target : sequence of 6 floats
            Per DOF: pose (m, rad) in displacement control or load (N, N·m) in load control.
        modes : sequence of 6 str
            ``"displacement"`` or ``"load"`` per DOF.

        Raises
        ------
        ValueError
            Not six finite values and six modes (nothing is sent).
        RemoteRefused
            The gateway answered NOK (its reason), or the connection failed.
        """
        values, modes = _checked(target, modes)
        triplets = []
        for dof, (value, mode) in enumerate(zip(values, modes)):
            triplets += [_AXIS_NAMES[dof % 3], _QUANTITY[(mode, dof // 3)], format_value(value)]
        transaction = f"t{next(self._ids)}"
        self._ask("propose", transaction, TEXT_ADDRESS, *triplets)
        self._ask("execute", transaction)
        pose, loads = self.measured()
        return StepResult(measured=pose, loads=loads, converged=True)

    def measured(self) -> tuple[list[float], list[float]]:
        """The remote control point now: pose (m, rad) and loads (N, N·m)."""
        reply = self._ask("get-control-point", self._session, TEXT_ADDRESS)
        triplets = reply[4:]
        if len(triplets) != 3 * len(CONTROL_POINT_ORDER):
            raise RemoteRefused(f"get-control-point answered {len(triplets)} tokens, "
                                f"expected {3 * len(CONTROL_POINT_ORDER)}")
        values = [0.0] * (2 * DOF_COUNT)
        for k in range(0, len(triplets), 3):
            axis, quantity, text = triplets[k:k + 3]
            if axis not in AXES or quantity not in QUANTITIES:
                raise RemoteRefused(f"get-control-point answered {axis} {quantity}")
            offset, mode = QUANTITIES[quantity]
            values[offset + AXES[axis] + (DOF_COUNT if mode == "load" else 0)] = float(text)
        return values[:DOF_COUNT], values[DOF_COUNT:]

    def stiffness(self) -> list[list[float]]:
        """The ``stiffness`` given at construction (6×6, specimen units).

        Raises
        ------
        ValueError
            None was given: the text protocol does not report one.
        """
        if self._stiffness is None:
            raise ValueError("the text protocol reports no stiffness: give the substructure's "
                             "initial_stiffness (6×6 at the control point) in the model")
        return self._stiffness.tolist()

    def close(self) -> None:
        """``close-session``: the remote box holds and its remote control is released."""
        if self.closed:
            return
        try:
            self._ask("close-session", self._session)
        except RemoteRefused:
            pass                     # the gateway ends the session when the connection goes
        finally:
            self._drop()

    # -- the line exchange -----------------------------------------------------------
    def _ask(self, *tokens: str) -> list[str]:
        """Send one message; its OK reply's tokens, or ``RemoteRefused`` with the NOK reason."""
        if self.closed:
            raise RemoteRefused("the text site is closed")
        try:
            self._sock.sendall("\t".join(tokens).encode() + b"\r\n")
            while b"\n" not in self._buffer:
                chunk = self._sock.recv(65536)
                if not chunk:
                    self._drop()
                    raise RemoteRefused("the text gateway closed the connection")
                self._buffer += chunk
        except OSError as error:
            self._drop()
            raise RemoteRefused(f"the text gateway did not answer {tokens[0]} ({error})") from None
        line, self._buffer = self._buffer.split(b"\n", 1)
        reply = line.decode(errors="replace").rstrip("\r").split("\t")
        if reply[0] == "NOK":
            raise RemoteRefused("\t".join(reply[3:]) or f"{tokens[0]} refused")
        if reply[0] != "OK" or len(reply) < 4 or reply[2] != tokens[1]:
            self._drop()
            raise RemoteRefused(f"the text gateway answered {tokens[0]} with {line[:80]!r}")
        return reply

    def _drop(self) -> None:
        self.closed = True
        self._sock.close()


class BinaryProtocolSite:
    """A remote box through the gateway's binary protocol (an ``ExperimentalSite``).

    Parameters
    ----------
    host, port : str, int
        The remote gateway's binary port (``lbcb-om serve --openfresco-port``),
        whose ``--openfresco-map`` is the identity over six DOFs.
    timeout_s : float
        Longest wait for any answer, s (a step included).

    Raises
    ------
    RemoteRefused
        The gateway cannot be reached, or ended the session at once (a map
        that is not six DOFs, remote control off or taken).
    """

    def __init__(self, host: str, port: int, timeout_s: float = DEFAULT_TIMEOUT_S):
        self._message = np.zeros(_BINARY_HEADER[-1])
        self._sock = _connect(host, port, timeout_s, "binary")
        self.closed = False
        try:
            self._sock.sendall(struct.pack(HEADER_FORMAT, *_BINARY_HEADER))
            self._stiffness_now()    # a gateway that will not serve this session closes it here
        except BaseException:
            self._drop()
            raise

    def step(self, target, modes) -> StepResult:
        """One trial, executed and committed; the measured displacement and force.

        Parameters
        ----------
        target : sequence of 6 floats
            Displacements (m, rad) from the session's zero; the loads on held DOFs are not sent.
        modes : sequence of 6 str
            ``"load"`` on the DOFs the remote map holds, ``"displacement"`` elsewhere.

        Raises
        ------
        ValueError
            Not six finite values and six modes (nothing is sent).
        RemoteRefused
            The gateway ended the session (the step was refused or failed).
        """
        values, modes = _checked(target, modes)
        trial = np.where(np.array(modes) == "load", 0.0, values)
        self._send(SET_TRIAL_RESPONSE, trial)
        daq = self._receive_after(GET_DAQ_RESPONSE)
        self._send(COMMIT_STATE)
        return StepResult(measured=daq[:DOF_COUNT].tolist(), loads=daq[DOF_COUNT:2 * DOF_COUNT].tolist(),
                          converged=True)

    def stiffness(self) -> list[list[float]]:
        """The remote tangent stiffness (the Broyden Jacobian) as the element sees it, 6×6;
        the held DOFs' rows and columns are zero."""
        return self._stiffness_now().tolist()

    def close(self) -> None:
        """DIE (99): the session ends, the remote box holds."""
        if self.closed:
            return
        try:
            self._send(DIE)
        except RemoteRefused:
            pass
        finally:
            self._drop()

    # -- messages ---------------------------------------------------------------------
    def _stiffness_now(self) -> np.ndarray:
        values = self._receive_after(GET_TANGENT_STIFF)
        return values.reshape((DOF_COUNT, DOF_COUNT), order="F")

    def _send(self, action: int, values=()) -> None:
        if self.closed:
            raise RemoteRefused("the binary site is closed")
        self._message[:] = 0.0
        self._message[0] = action
        self._message[1:1 + len(values)] = values
        try:
            self._sock.sendall(self._message.astype("<f8", copy=False).tobytes())
        except OSError as error:
            self._drop()
            raise RemoteRefused(f"the binary gateway is gone ({error})") from None

    def _receive_after(self, action: int) -> np.ndarray:
        self._send(action)
        reply = bytearray(8 * _BINARY_HEADER[-1])
        view, got = memoryview(reply), 0
        try:
            while got < len(reply):
                n = self._sock.recv_into(view[got:])
                if n == 0:
                    self._drop()
                    raise RemoteRefused(_BINARY_SESSION_ENDED)
                got += n
        except OSError as error:
            self._drop()
            raise RemoteRefused(f"the binary gateway did not answer ({error})") from None
        values = np.frombuffer(bytes(reply), dtype="<f8")
        if np.all(np.isnan(values)):        # a session it refused or ended: NaN to every request until DIE
            self.close()
            raise RemoteRefused(_BINARY_SESSION_ENDED)
        return values

    def _drop(self) -> None:
        self.closed = True
        self._sock.close()


def remote_site_factory(site_model):
    """The ``ExperimentalSite`` of a model file's remote site.

    Parameters
    ----------
    site_model : backend.hybrid.model_file.RemoteSite
        ``kind`` ``"text"`` or ``"binary"``, ``host``, ``port`` and, for text, ``api_key``.

    Raises
    ------
    ValueError
        Another kind, or an API key for the binary protocol (which has none).
    RemoteRefused
        The remote gateway cannot be reached or refused the session.
    """
    if site_model.kind == "text":
        return TextProtocolSite(site_model.host, site_model.port, api_key=site_model.api_key)
    if site_model.kind == "binary":
        if site_model.api_key is not None:
            raise ValueError("the binary protocol has no API key (the gateway's allow-list guards it)")
        return BinaryProtocolSite(site_model.host, site_model.port)
    raise ValueError(f"not a remote site: {site_model.kind!r} (text or binary)")


def _connect(host: str, port: int, timeout_s: float, protocol: str) -> socket.socket:
    if not timeout_s > 0:
        raise ValueError("timeout_s must be > 0")
    try:
        sock = socket.create_connection((host, port), timeout=timeout_s)
    except OSError as error:
        raise RemoteRefused(f"cannot reach the {protocol} gateway at {host}:{port} ({error})") from None
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock


def _six_by_six(matrix) -> np.ndarray:
    k = np.array(matrix, dtype=float)
    if k.shape != (DOF_COUNT, DOF_COUNT) or not np.all(np.isfinite(k)):
        raise ValueError("the stiffness must be a finite 6x6 matrix")
    return k
