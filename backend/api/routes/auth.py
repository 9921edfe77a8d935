from __future__ import annotations

import asyncio
from datetime import timedelta

from fastapi import APIRouter, HTTPException, Request, Response, status
from starlette.concurrency import run_in_threadpool

from backend.api.deps import SESSION_COOKIE, CurrentUser, SessionDep, set_session_cookie, token_from
from backend.api.schemas import LoginRequest, LoginResponse, UserPublic
from backend.core.login_throttle import retry_after_header
from backend.api.routes.invitations import GuestPublic
from backend.services import auth, control_handover, invitations

router = APIRouter(prefix="/api/auth", tags=["auth"])
WRONG_LOGIN = "wrong username or password"


@router.post("/login", response_model=LoginResponse)
async def login(body: LoginRequest, request: Request, response: Response, session: SessionDep):
    """Open a session, under the back-off of :mod:`backend.core.login_throttle`: refused with 429
    (no password check) while this username backs off from this address.

    Asynchronous, with the database and the password check in the thread pool, so that the wait
    that stands in for a skipped check holds no worker thread.
    """
    settings, throttle = request.app.state.settings, request.app.state.login_throttle
    address = request.client.host if request.client else None
    known = await run_in_threadpool(_is_user, session, body.username)
    wait_s = throttle.admit(body.username, address, known)
    if wait_s > 0:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, "too many failed logins: try again later",
                            headers={"Retry-After": retry_after_header(wait_s)})
    if not known and not throttle.hashes_unknown_names(address):
        throttle.failed(body.username, address, known=False)
        await asyncio.sleep(await run_in_threadpool(auth.password_check_s))
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, WRONG_LOGIN)
    try:
        issued = await run_in_threadpool(auth.login, session, body.username, body.password,
                                         lifetime=timedelta(hours=settings.session_hours))
    except auth.AuthenticationFailed:
        throttle.failed(body.username, address, known)
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, WRONG_LOGIN) from None
    throttle.succeeded(body.username, address)
    set_session_cookie(request, response, issued.token, settings.session_hours)
    return LoginResponse(token=issued.token, expires_at=issued.expires_at,
                         user=UserPublic.model_validate(issued.user))


def _is_user(session, username: str) -> bool:
    """:func:`auth.is_user`, and the connection back to the pool at once: the answer may wait
    next (a skipped hash's time) and must not hold one of the pool's few connections meanwhile,
    or a spray of names exhausts the pool and every other request waits behind it."""
    try:
        return auth.is_user(session, username)
    finally:
        session.rollback()


@router.post("/logout")
def logout(request: Request, response: Response, session: SessionDep, user: CurrentUser) -> dict:
    """End the session; a holder of control who logs out leaves the box holding (motion
    cancelled, pressure unchanged) and control free (:func:`control_handover.session_ended`)."""
    auth.logout(session, token_from(request.headers, request.cookies))
    if not isinstance(user, invitations.Guest):
        control_handover.session_ended(request.app.state.handover, request.app.state.bridge, session, user,
                                       "logged out")
    response.delete_cookie(SESSION_COOKIE, path=request.scope.get("root_path") or "/")
    return {"logged_out": True}


@router.get("/me", response_model=UserPublic | GuestPublic)
def me(user: CurrentUser):
    """The logged-in user, or the guest of an invitation session."""
    if isinstance(user, invitations.Guest):
        return GuestPublic.of(user)
    return UserPublic.model_validate(user)
