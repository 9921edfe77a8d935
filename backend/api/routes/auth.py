from __future__ import annotations

from datetime import timedelta

from fastapi import APIRouter, HTTPException, Request, Response, status

from backend.api.deps import SESSION_COOKIE, CurrentUser, SessionDep, token_from
from backend.api.schemas import LoginRequest, LoginResponse, UserPublic
from backend.core.login_throttle import retry_after_header
from backend.services import auth

router = APIRouter(prefix="/api/auth", tags=["auth"])


@router.post("/login", response_model=LoginResponse)
def login(body: LoginRequest, request: Request, response: Response, session: SessionDep):
    """Open a session; refused with 429 (no password check) while the username or address is backing off."""
    settings, throttle = request.app.state.settings, request.app.state.login_throttle
    address = request.client.host if request.client else None
    wait_s = throttle.retry_after_s(body.username, address)
    if wait_s > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, "too many failed logins: try again later",
                            headers={"Retry-After": retry_after_header(wait_s)})
    try:
        issued = auth.login(session, body.username, body.password,
                            lifetime=timedelta(hours=settings.session_hours))
    except auth.AuthenticationFailed:
        throttle.failed(body.username, address)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "wrong username or password") from None
    throttle.succeeded(body.username)
    response.set_cookie(SESSION_COOKIE, issued.token, httponly=True, samesite="strict",
                        max_age=int(settings.session_hours * 3600))
    return LoginResponse(token=issued.token, expires_at=issued.expires_at,
                         user=UserPublic.model_validate(issued.user))


@router.post("/logout")
def logout(request: Request, response: Response, session: SessionDep, user: CurrentUser) -> dict:
    auth.logout(session, token_from(request.headers, request.cookies))
    response.delete_cookie(SESSION_COOKIE)
    return {"logged_out": True}


@router.get("/me", response_model=UserPublic)
def me(user: CurrentUser):
    return user
