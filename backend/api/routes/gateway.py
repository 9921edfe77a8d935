"""The gateway's side of the backend (DESIGN §2, §9; report §5.4.3).

Two kinds of routes:

- for people: ``GET /api/gateway`` (viewer) and ``POST /api/gateway/remote-control``
  (an operator or admin holding control) to enable or disable remote control;
- for the gateway process only, under ``/api/gateway/internal/``: authenticated by
  the per-start gateway token (header ``X-Gateway-Token``), they are the gateway's
  ``RemoteBox`` (open, check, step, measured, stiffness, hold, close, sessions).
  The gateway is its own identity with its own role: it may send only the worker
  commands of ``commands.GATEWAY_COMMANDS``, and every remote command is audited
  with the remote session and the client's address.

Remote control is refused unless enabled (here, or ``lbcb-om serve --remote-control``);
one remote session holds it at a time; the local e-stop wins (the worker refuses
motion until it is reset, and a step it ends is answered as not converged).
"""

from __future__ import annotations

import hmac
import logging
import threading
import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Header, HTTPException, Request
from pydantic import BaseModel, Field

from backend.api import commands, deps
from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.schemas import JsonObject
from backend.runtime.bridge import WorkerUnavailable
from backend.services import audit, auth, runs
from control_worker.geometry import DOF_NAMES
from control_worker.worker.client import WorkerError

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/gateway", tags=["gateway"])

#: Worker phases in which a step is still under way.
MOVING_PHASES = frozenset({"balancing", "ramp", "converge", "hold", "mixed-iteration", "function-generator"})
#: Longest a remote step may take before the backend holds the box and refuses it, s.
STEP_TIMEOUT_S = 600.0
#: Sessions reported by a gateway older than this are not shown (the gateway is gone), s.
SESSIONS_STALE_S = 5.0
POLL_PERIOD_S = 0.01


class RemoteControl:
    """The backend's remote-control state: the switch, the holder, the gateway's report.

    Parameters
    ----------
    enabled : bool
        Initial state of the switch (``serve --remote-control``: enabled).
    token : str
        The gateway's per-start token.
    """

    def __init__(self, enabled: bool, token: str):
        self.enabled = enabled
        self.token = token
        self.holder: tuple[str, str] | None = None      # (client address, session id)
        self.aborts = 0                                 # worker abort events seen
        self.holds = 0                                  # remote steps held (cancelled) from here
        self.sessions: list[dict] = []
        self.sessions_at = 0.0
        self._lock = threading.Lock()

    def on_worker_event(self, event: str, data: dict) -> None:
        """The bridge's event hook: counts aborts (a trip, a timeout, an e-stop ended a step)."""
        if event == "abort":
            self.aborts += 1

    def report(self) -> dict:
        """For ``/api/health`` and ``GET /api/gateway``."""
        fresh = time.monotonic() - self.sessions_at < SESSIONS_STALE_S
        return {"remote_control": self.enabled,
                "holder": None if self.holder is None else {"client": self.holder[0], "session": self.holder[1]},
                "sessions": self.sessions if fresh else []}


def _remote(request: Request) -> RemoteControl:
    return request.app.state.remote_control


def _gateway_caller(request: Request, session: SessionDep,
                    x_gateway_token: str | None = Header(None)) -> RemoteControl:
    """The remote-control state, once the caller proved it is the gateway (its token);
    anyone else is refused before the body is read: 401 without a login, 403 with one."""
    remote = _remote(request)
    if x_gateway_token is not None and hmac.compare_digest(x_gateway_token.encode(), remote.token.encode()):
        return remote
    deps.current_user(request, session)             # 401 unless logged in
    raise auth.InsufficientRole("only the gateway process may use /api/gateway/internal")


GatewayCaller = Annotated[RemoteControl, Depends(_gateway_caller)]


def _refuse(reason: str):
    raise HTTPException(status_code=409, detail=reason)


class RemoteSwitch(BaseModel):
    enabled: bool


class RemoteOpen(BaseModel):
    client: str = Field(max_length=128)
    session: str = Field(max_length=128)


class RemoteTarget(BaseModel):
    target: list[float] = Field(min_length=6, max_length=6)
    modes: list[str] = Field(min_length=6, max_length=6)


class RemoteHold(BaseModel):
    reason: str = Field(max_length=256)


class GatewaySessions(BaseModel):
    sessions: list[JsonObject] = Field(max_length=64)


# -- for people ----------------------------------------------------------------------
@router.get("")
def gateway_state(request: Request, user: ViewerUser) -> dict:
    """Whether remote control is enabled, who holds it, the gateway's open sessions."""
    return _remote(request).report()


@router.post("/remote-control")
def switch_remote_control(request: Request, body: RemoteSwitch, session: SessionDep,
                          user: ControllingUser) -> dict:
    """Enable or disable remote control (an operator or admin holding control). Disabling
    while a remote session holds it holds the box and ends that session's control."""
    remote = _remote(request)
    with remote._lock:
        remote.enabled = body.enabled
        holder = remote.holder
        if not body.enabled:
            remote.holder = None
    if holder is not None and not body.enabled:
        _hold_worker(request, "remote control disabled")
    audit.record(session, "remote-control", f"{user.username}: remote control "
                 f"{'enabled' if body.enabled else 'disabled'}", user=user, run=runs.open_run(session),
                 data={"enabled": body.enabled})
    return remote.report()


# -- for the gateway -----------------------------------------------------------------
@router.post("/internal/open")
def remote_open(request: Request, body: RemoteOpen, session: SessionDep, remote: GatewayCaller) -> dict:
    with remote._lock:
        if not remote.enabled:
            _refuse("remote control is not enabled")
        if remote.holder is not None:
            _refuse(f"another remote session ({remote.holder[1]}) holds control")
        remote.holder = (body.client, body.session)
    _audit(request, session, "remote-open", "opened a session", {})
    return {"opened": True}


@router.post("/internal/close")
def remote_close(request: Request, session: SessionDep, remote: GatewayCaller) -> dict:
    if remote.holder is not None:
        _audit(request, session, "remote-close", "closed its session", {})
    remote.holder = None
    return {"closed": True}


@router.post("/internal/check")
def remote_check(request: Request, body: RemoteTarget, remote: GatewayCaller) -> dict:
    _require_holder(remote)
    _check_target(request, body)
    return {"accepted": True}


@router.post("/internal/step")
def remote_step(request: Request, body: RemoteTarget, session: SessionDep, remote: GatewayCaller) -> dict:
    """One step to ``target``: sent to the worker as ``step`` (mixed when a mode is load),
    answered once the worker is idle again (converged) or has ended it (not converged)."""
    _require_holder(remote)
    _check_target(request, body)
    load_axes = [name for name, mode in zip(DOF_NAMES, body.modes) if mode == "load"]
    params = {"target": body.target, "load_axes": load_axes}
    aborts, holds = remote.aborts, remote.holds
    _audit(request, session, "command", "step", {"method": "step", "params": params})
    _send(request, "step", params)
    deadline = time.monotonic() + STEP_TIMEOUT_S
    phase = _send(request, "status", {})["phase"]
    while phase in MOVING_PHASES:
        if time.monotonic() > deadline or remote.holder is None:
            _hold_worker(request, "remote step timed out" if remote.holder else "remote control withdrawn")
            _refuse("the step did not end in time; the box holds")
        time.sleep(POLL_PERIOD_S)
        phase = _send(request, "status", {})["phase"]
    pose, loads, _ = _measured(request)
    converged = phase == "idle" and remote.aborts == aborts and remote.holds == holds
    return {"measured": pose, "loads": loads, "converged": converged, "phase": phase}


@router.post("/internal/measured")
def remote_measured(request: Request, remote: GatewayCaller) -> dict:
    pose, loads, stiffness = _measured(request)
    return {"measured": pose, "loads": loads, "stiffness": stiffness}


@router.post("/internal/hold")
def remote_hold(request: Request, body: RemoteHold, session: SessionDep, remote: GatewayCaller) -> dict:
    if remote.holder is not None:
        _hold_worker(request, body.reason)
        _audit(request, session, "remote-hold", f"hold: {body.reason}", {"reason": body.reason})
    return {"holding": True}


@router.post("/internal/sessions")
def remote_sessions(body: GatewaySessions, remote: GatewayCaller) -> dict:
    remote.sessions, remote.sessions_at = body.sessions, time.monotonic()
    return {"enabled": remote.enabled}


# -- helpers -------------------------------------------------------------------------
def _require_holder(remote: RemoteControl) -> None:
    if not remote.enabled:
        _refuse("remote control is not enabled")
    if remote.holder is None:
        _refuse("no remote session open")


def _check_target(request: Request, body: RemoteTarget) -> None:
    """Refuse (409, nothing sent) a target outside the limits in force: the displacement
    band and the step increment from the present target on displacement DOFs, the load
    band on load DOFs, NaN/Inf, unknown modes."""
    if any(mode not in ("displacement", "load") for mode in body.modes):
        _refuse("modes are displacement or load")
    values = np.array(body.target, dtype=float)
    if not np.all(np.isfinite(values)):
        _refuse("target not finite")
    limits = request.app.state.worker_config.limit_settings()
    loaded = np.array([mode == "load" for mode in body.modes])
    lower = np.where(loaded, limits.load.lower, limits.displacement.lower)
    upper = np.where(loaded, limits.load.upper, limits.displacement.upper)
    outside = [f"{name}={value:.6g}" for name, value, lo, hi in zip(DOF_NAMES, values, lower, upper)
               if not lo <= value <= hi]
    if outside:
        _refuse(f"target outside the limits: {', '.join(outside)}")
    present = np.array(_send(request, "status", {})["target_pose"], dtype=float).reshape(-1)[:6]
    steps = np.abs(values - present)
    too_far = [f"{name} by {step:.6g}" for name, step, limit, load in
               zip(DOF_NAMES, steps, limits.increment_cartesian, loaded) if not load and step > limit]
    if too_far:
        _refuse(f"step increment beyond the limits: {', '.join(too_far)}")


def _send(request: Request, method: str, params: dict):
    """A worker command the gateway's role allows; a refusal is a 409 (nothing moved)."""
    commands.authorize_gateway(method)
    try:
        return request.app.state.bridge.call(method, params)
    except WorkerError as exc:
        _refuse(f"{exc.code}: {exc}")
    except (WorkerUnavailable, TimeoutError) as exc:
        _refuse(f"the control worker is not available ({exc})")


def _hold_worker(request: Request, reason: str) -> None:
    """End the running step where it is (worker ``cancel``: the command holds)."""
    _remote(request).holds += 1
    try:
        _send(request, "cancel", {})
    except HTTPException as exc:
        log.warning("remote hold (%s) not sent: %s", reason, exc.detail)


def _measured(request: Request) -> tuple[list[float], list[float], list[list[float]]]:
    reader = request.app.state.telemetry.reader()
    if reader is None:
        _refuse("no telemetry from the control worker")
    snapshot = reader.snapshot()
    pose = np.asarray(snapshot["measured_displacement"], dtype=float).reshape(-1)[:6]
    loads = np.asarray(snapshot["measured_load"], dtype=float).reshape(-1)[:6]
    stiffness = np.asarray(snapshot["stiffness"], dtype=float).reshape(-1)[:36].reshape(6, 6)
    initial = request.app.state.worker_config.initial_stiffness
    if not stiffness.any() and initial is not None:     # published after the first mixed step
        stiffness = np.array(initial, dtype=float)
    return pose.tolist(), loads.tolist(), stiffness.tolist()


def _audit(request: Request, session, kind: str, what: str, data: dict) -> None:
    """An audit event naming the remote session and the client's address."""
    holder = _remote(request).holder or ("?", "?")
    data = {**data, "client": holder[0], "session": holder[1]}
    try:
        audit.record(session, kind, f"gateway {holder[0]} session {holder[1]}: {what}",
                     run=runs.open_run(session), data=data)
    except Exception:  # noqa: BLE001 - an audit failure is logged, the command answered by the worker
        session.rollback()
        log.exception("the audit of a remote %s failed", kind)
