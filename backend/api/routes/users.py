from __future__ import annotations

from fastapi import APIRouter, HTTPException, status

from backend.api.deps import AdminUser, SessionDep
from backend.api.schemas import UserCreate, UserPublic, UserUpdate
from backend.services import users

router = APIRouter(prefix="/api/users", tags=["users"])


@router.get("", response_model=list[UserPublic])
def list_users(session: SessionDep, admin: AdminUser):
    return users.list_users(session)


@router.post("", response_model=UserPublic, status_code=status.HTTP_201_CREATED)
def create_user(body: UserCreate, session: SessionDep, admin: AdminUser):
    try:
        return users.create_user(session, body.username, body.password, body.role, created_by=admin)
    except users.InvalidUser as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.patch("/{username}", response_model=UserPublic)
def update_user(username: str, body: UserUpdate, session: SessionDep, admin: AdminUser):
    user = users.get_by_username(session, username)
    if user is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no user {username!r}")
    try:
        if body.password is not None:
            users.set_password(session, user, body.password, changed_by=admin)
        if body.role is not None:
            users.set_role(session, user, body.role, changed_by=admin)
        if body.disabled is not None:
            users.set_disabled(session, user, body.disabled, changed_by=admin)
    except users.InvalidUser as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    except users.LastAdmin as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    return user
