"""The gateway's side of the backend (DESIGN §2, §9; report §5.4.3).

Routes for people: ``GET /api/gateway`` (viewer) and ``POST /api/gateway/remote-control``
(an operator or admin holding control) to enable or disable remote control.

The gateway process itself does not come this way: it calls the backend over its
link (``backend/runtime/gateway_link.py``, a Unix-domain socket authenticated by the
per-start gateway token), under its own identity with its own role: it may send only
the worker commands of ``commands.GATEWAY_COMMANDS``, and every remote command is
audited with the remote session and the client's address.

Remote control is refused unless enabled (here, or ``lbcb-om serve --remote-control``);
one remote session holds it at a time; the local e-stop wins (the worker refuses
motion until it is reset, and a step it ends is answered as not converged).
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.services import audit, remote_control, runs

router = APIRouter(prefix="/api/gateway", tags=["gateway"])


def _remote(request: Request) -> remote_control.RemoteControl:
    return request.app.state.remote_control


class RemoteSwitch(BaseModel):
    enabled: bool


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
