from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, status

from backend.api.deps import AdminUser, SessionDep
from backend.api.schemas import MAX_USERNAME_LENGTH, UserCreate, UserPublic, UserUpdate
from backend.services import users

router = APIRouter(prefix="/api/users", tags=["users"])


@router.get("", response_model=list[UserPublic])
def list_users(session: SessionDep, admin: AdminUser):
    return users.list_users(session)


@router.post("", response_model=UserPublic, status_code=status.HTTP_201_CREATED)
def create_user(body: UserCreate, session: SessionDep, admin: AdminUser):
    return users.create_user(session, body.username, body.password, body.role, created_by=admin)


@router.patch("/{username}", response_model=UserPublic)
def update_user(username: Annotated[str, Path(max_length=MAX_USERNAME_LENGTH)], body: UserUpdate,
                session: SessionDep, admin: AdminUser):
    """Change password, role and/or enabled state: all of them or, if one is refused, none."""
    user = users.get(session, username)
    users.update_user(session, user, password=body.password, role=body.role, disabled=body.disabled,
                      changed_by=admin)
    return user
