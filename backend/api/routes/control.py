"""Control of the box: the holder, claim and release, requests and their answers, takeover.

See :mod:`backend.services.control` (the lease) and :mod:`backend.services.control_handover`
(requests, answers, the hold at every involuntary change of holder).
"""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Body, Query, Request
from fastapi.exceptions import RequestValidationError

from backend.api.deps import CurrentUser, OperatorUser, SessionDep
from backend.api.schemas import ControlState, ControlView, TakeoverReason, TakeoverReasonText
from backend.services import auth, control, control_handover

router = APIRouter(prefix="/api/control", tags=["control"])


def _handover(request: Request) -> control_handover.Handover:
    return request.app.state.handover


@router.get("", response_model=ControlView)
def get_control(request: Request, session: SessionDep, user: CurrentUser):
    """Who holds control and since when, the request waiting for the holder's answer (with its
    deadline), and the handover notices of the last minute the reader should see."""
    handover, now = _handover(request), time.monotonic()
    pending = control_handover.current_request(handover, session, now)
    lease = control.lease(session)
    holder = control.holder(session)
    settings = request.app.state.settings
    return ControlView(holder=None if holder is None else holder.username,
                       since=None if lease is None else lease.since,
                       request=None if pending is None else pending.view(now),
                       notices=handover.notices_for(getattr(user, "username", None), now),
                       request_timeout_s=handover.request_timeout_s,
                       socket_watchdog_s=settings.control_socket_watchdog_s)


@router.post("/claim", response_model=ControlState)
def claim(request: Request, session: SessionDep, user: OperatorUser, force: bool = False,
          reason: Annotated[TakeoverReasonText | None, Query()] = None,
          body: Annotated[TakeoverReason | None, Body()] = None):
    """Take exclusive control. ``force=true``: an admin takes it over from whoever holds it, with
    a ``reason`` (in the body or the query; 1-200 characters), audited and told to the previous
    holder; the box holds first (motion cancelled, pressure unchanged)."""
    if force and not auth.has_role(user, "admin"):
        raise auth.InsufficientRole("only an admin may take control over")
    reason = body.reason if body is not None else reason
    if force and reason is None:
        raise RequestValidationError([{"loc": ("query", "reason"), "type": "missing",
                                       "msg": "taking control over needs a reason"}])
    control_handover.claim(_handover(request), request.app.state.bridge, session, user, force=force,
                           reason=reason)
    return ControlState(holder=user.username)


@router.post("/release", response_model=ControlState)
def release(request: Request, session: SessionDep, user: OperatorUser):
    if not control_handover.release(_handover(request), session, user):
        raise control.NotInControl(f"{user.username} does not hold control")
    return ControlState(holder=None)


@router.post("/request", response_model=ControlView)
def ask(request: Request, session: SessionDep, user: OperatorUser):
    """Ask the holder for control: their page shows the request until they answer or it lapses."""
    control_handover.request(_handover(request), session, user)
    return get_control(request, session, user)


@router.post("/request/accept", response_model=ControlState)
def accept(request: Request, session: SessionDep, user: OperatorUser):
    """The holder hands control to the requester; the box holds first."""
    taker = control_handover.accept(_handover(request), request.app.state.bridge, session, user)
    return ControlState(holder=taker.username)


@router.post("/request/decline", response_model=ControlState)
def decline(request: Request, session: SessionDep, user: OperatorUser):
    """The holder keeps control; the requester is told."""
    control_handover.decline(_handover(request), session, user)
    return ControlState(holder=user.username)


@router.post("/request/withdraw", response_model=ControlView)
def withdraw(request: Request, session: SessionDep, user: OperatorUser):
    """The requester takes their request back."""
    control_handover.withdraw(_handover(request), session, user)
    return get_control(request, session, user)
