from __future__ import annotations

from fastapi import APIRouter

from backend.api.deps import CurrentUser, OperatorUser, SessionDep
from backend.api.schemas import ControlState
from backend.services import auth, control

router = APIRouter(prefix="/api/control", tags=["control"])


@router.get("", response_model=ControlState)
def get_control(session: SessionDep, user: CurrentUser):
    holder = control.holder(session)
    return ControlState(holder=None if holder is None else holder.username)


@router.post("/claim", response_model=ControlState)
def claim(session: SessionDep, user: OperatorUser, force: bool = False):
    """Take exclusive control; an admin may take it over from another operator (audited)."""
    if force and not auth.has_role(user, "admin"):
        raise auth.InsufficientRole("only an admin may take control over")
    control.claim(session, user, force=force)
    return ControlState(holder=user.username)


@router.post("/release", response_model=ControlState)
def release(session: SessionDep, user: OperatorUser):
    if not control.release(session, user):
        raise control.NotInControl(f"{user.username} does not hold control")
    return ControlState(holder=None)
