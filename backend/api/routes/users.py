"""User accounts (admin only): list with last login and open sessions, create, and change
role, enabled state or password (``backend.services.users``: audited, all or nothing, the
last enabled admin kept). Disabling a user or setting a new password ends their sessions
at once, the cached ones (e-stop, websockets) included."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated

from fastapi import APIRouter, Path, Request, status

from backend.api.deps import AdminUser, SessionDep
from backend.api.schemas import MAX_USERNAME_LENGTH, UserCreate, UserPublic, UserUpdate
from backend.services import control, control_handover, users

router = APIRouter(prefix="/api/users", tags=["users"])


class UserAccount(UserPublic):
    """A user as the admin's Users page lists them."""

    last_login: datetime | None      # the newest login in the event log; None: never (or purged)
    open_sessions: int


@router.get("", response_model=list[UserAccount])
def list_users(session: SessionDep, admin: AdminUser):
    return [UserAccount(id=user.id, username=user.username, role=user.role, disabled=user.disabled,
                        created_at=user.created_at, last_login=last_login, open_sessions=sessions)
            for user, last_login, sessions in users.list_accounts(session)]


@router.post("", response_model=UserPublic, status_code=status.HTTP_201_CREATED)
def create_user(body: UserCreate, session: SessionDep, admin: AdminUser):
    return users.create_user(session, body.username, body.password, body.role, created_by=admin)


@router.patch("/{username}", response_model=UserPublic)
def update_user(username: Annotated[str, Path(max_length=MAX_USERNAME_LENGTH)], body: UserUpdate,
                request: Request, session: SessionDep, admin: AdminUser):
    """Change password, role and/or enabled state: all of them or, if one is refused, none."""
    user = users.get(session, username)
    held_control = getattr(control.holder(session), "id", None) == user.id
    users.update_user(session, user, password=body.password, role=body.role, disabled=body.disabled,
                      changed_by=admin)
    if held_control and control.holder(session) is None:
        # they lost control by this change, so nobody is in charge of the motion: the box holds
        held = request.app.state.handover.hold(request.app.state.bridge,
                                               f"{admin.username} changed {user.username}'s account")
        request.app.state.handover.notify(
            "control-session-ended", f"{user.username} lost control ({admin.username} changed the account): "
            f"control is free; {control_handover.holding_text(held)}, pressure unchanged")
    if body.password is not None or body.disabled or body.role is not None:
        request.app.state.estop_path.sessions.forget_user(
            user.id, ended=body.password is not None or bool(body.disabled))
    return user
