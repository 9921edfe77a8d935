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
import time
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Request
from pydantic import BaseModel, Field

from backend.api import deps
from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.schemas import JsonObject
from backend.services import audit, auth, remote_control, runs

log = logging.getLogger(__name__)

router = APIRouter(prefix="/api/gateway", tags=["gateway"])

def _remote(request: Request) -> remote_control.RemoteControl:
    return request.app.state.remote_control


def _gateway_caller(request: Request, session: SessionDep,
                    x_gateway_token: str | None = Header(None)) -> remote_control.RemoteControl:
    """The remote-control state, once the caller proved it is the gateway (its token);
    anyone else is refused before the body is read: 401 without a login, 403 with one."""
    remote = _remote(request)
    if x_gateway_token is not None and hmac.compare_digest(x_gateway_token.encode(), remote.token.encode()):
        return remote
    deps.current_user(request, session)             # 401 unless logged in
    raise auth.InsufficientRole("only the gateway process may use /api/gateway/internal")


GatewayCaller = Annotated[remote_control.RemoteControl, Depends(_gateway_caller)]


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
        remote_control.hold_worker(request.app.state, "remote control disabled")
    audit.record(session, "remote-control", f"{user.username}: remote control "
                 f"{'enabled' if body.enabled else 'disabled'}", user=user, run=runs.open_run(session),
                 data={"enabled": body.enabled})
    return remote.report()


# -- for the gateway -----------------------------------------------------------------
@router.post("/internal/open")
def remote_open(request: Request, body: RemoteOpen, session: SessionDep, remote: GatewayCaller) -> dict:
    with remote._lock:
        if not remote.enabled:
            remote_control.refuse("remote control is not enabled")
        if remote.holder is not None:
            remote_control.refuse(f"another remote session ({remote.holder[1]}) holds control")
        hybrid = request.app.state.hybrid_runs.local_box_run()
        if hybrid is not None:
            remote_control.refuse(f"hybrid run {hybrid} drives the box (abort it or let it end first)")
        remote.holder = (body.client, body.session)
    remote_control.audit_remote(request.app.state, session, "remote-open", "opened a session", {})
    return {"opened": True}


@router.post("/internal/close")
def remote_close(request: Request, session: SessionDep, remote: GatewayCaller) -> dict:
    if remote.holder is not None:
        remote_control.audit_remote(request.app.state, session, "remote-close", "closed its session", {})
    remote.holder = None
    return {"closed": True}


@router.post("/internal/check")
def remote_check(request: Request, body: RemoteTarget, remote: GatewayCaller) -> dict:
    remote_control.require_holder(remote)
    remote_control.check_target(request.app.state, body.target, body.modes)
    return {"accepted": True}


@router.post("/internal/step")
def remote_step(request: Request, body: RemoteTarget, session: SessionDep, remote: GatewayCaller) -> dict:
    """One step to ``target``, answered once it ended (``remote_control.run_step``)."""
    return remote_control.run_step(request.app.state, session, body.target, body.modes)


@router.post("/internal/measured")
def remote_measured(request: Request, remote: GatewayCaller) -> dict:
    pose, loads, stiffness = remote_control.measured(request.app.state)
    return {"measured": pose, "loads": loads, "stiffness": stiffness}


@router.post("/internal/stiffness")
def remote_stiffness(request: Request, remote: GatewayCaller) -> dict:
    """The stiffness Jacobian (409 while none is known)."""
    return {"stiffness": remote_control.stiffness(request.app.state)}


@router.post("/internal/hold")
def remote_hold(request: Request, body: RemoteHold, session: SessionDep, remote: GatewayCaller) -> dict:
    if remote.holder is not None:
        remote_control.hold_worker(request.app.state, body.reason)
        remote_control.audit_remote(request.app.state, session, "remote-hold", f"hold: {body.reason}", {"reason": body.reason})
    return {"holding": True}


@router.post("/internal/sessions")
def remote_sessions(body: GatewaySessions, remote: GatewayCaller) -> dict:
    remote.sessions, remote.sessions_at = body.sessions, time.monotonic()
    return {"enabled": remote.enabled}


