"""Typed dependencies: the database session, the current user, role and control checks."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import timedelta
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Response, status
from sqlalchemy.orm import Session

from backend.db.models import User
from backend.services import auth, control

SESSION_COOKIE = "lbcb_session"


def set_session_cookie(request: Request, response: Response, token: str, lifetime_h: float) -> None:
    """The session cookie: HttpOnly, SameSite=Strict, ``Secure`` when the request came over HTTPS
    (TLS in the server, or a trusted proxy's ``X-Forwarded-Proto``), scoped to the app's root path."""
    response.set_cookie(SESSION_COOKIE, token, httponly=True, samesite="strict", max_age=int(lifetime_h * 3600),
                        secure=request.url.scheme == "https", path=request.scope.get("root_path") or "/")


def get_db(request: Request) -> Iterator[Session]:
    with request.app.state.sessionmaker() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_db)]


def token_from(request_headers, cookies) -> str | None:
    header = request_headers.get("authorization", "")
    if header.lower().startswith("bearer "):
        return header[7:].strip() or None
    return cookies.get(SESSION_COOKIE)


def current_user(request: Request, session: SessionDep) -> User:
    token = token_from(request.headers, request.cookies)
    idle_timeout = timedelta(minutes=request.app.state.settings.session_idle_minutes)
    user = auth.resolve(session, token, idle_timeout=idle_timeout) if token else None
    if user is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "log in first",
                            headers={"WWW-Authenticate": "Bearer"})
    return user


CurrentUser = Annotated[User, Depends(current_user)]


def _role(role: str):
    def check(user: CurrentUser) -> User:
        if not auth.has_role(user, role):
            raise HTTPException(status.HTTP_403_FORBIDDEN, f"this needs the {role} role")
        return user
    return check


ViewerUser = Annotated[User, Depends(_role("viewer"))]
OperatorUser = Annotated[User, Depends(_role("operator"))]
AdminUser = Annotated[User, Depends(_role("admin"))]


def _in_control(user: OperatorUser, session: SessionDep) -> User:
    control.require_control(session, user)          # NotInControl: 409 (backend.api.errors)
    return user


ControllingUser = Annotated[User, Depends(_in_control)]
