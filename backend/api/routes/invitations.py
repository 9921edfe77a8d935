"""Viewer invitations (:mod:`backend.services.invitations`): the admin's API and the link's pages.

- ``POST /api/invitations`` (admin): ``{label, hours, run_id?}`` → the invitation,
  its token (shown once) and the link to hand out, ``<base>/invite/<token>``.
- ``GET /api/invitations`` (admin): the active ones (``?all=true``: also the
  expired and revoked); ``POST /api/invitations/{id}/revoke`` (admin): revoked,
  its sessions ended.
- ``GET /invite/<token>``: a page saying who is invited to watch what, until
  when, with a "Watch" button; it changes nothing, so a link preview uses
  nothing. ``POST /invite/<token>`` (the button): opens the viewer session
  (cookie as for a login) and redirects to the dashboard. A link that opens
  nothing (expired, revoked, its run ended, unknown) answers a short page in
  words, status 410 (404 unknown); never a traceback.
  Refused links back off per address like failed logins
  (:mod:`backend.core.login_throttle`).
"""

from __future__ import annotations

import html
from datetime import datetime, timedelta
from typing import Annotated

from fastapi import APIRouter, Path, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse
from pydantic import BaseModel, Field

from backend.api.deps import AdminUser, SessionDep, set_session_cookie
from backend.core.login_throttle import retry_after_header
from backend.core.security import hash_token
from backend.services import invitations

router = APIRouter(tags=["invitations"])

InvitationToken = Annotated[str, Path(min_length=16, max_length=100, pattern=r"^[A-Za-z0-9_-]+$")]
InvitationId = Annotated[int, Path(ge=1, le=2**63 - 1)]
UNKNOWN_LINK = "This invitation link is not known here"


class InvitationCreate(BaseModel):
    """What the admin asks for: for whom, for how long (h), optionally one open run."""

    label: str = Field(min_length=1, max_length=100, description="whom the invitation is for")
    hours: float = Field(24.0, ge=5 / 60, le=30 * 24, description="its lifetime, h (5 min to 30 days)")
    run_id: int | None = Field(None, ge=1, le=2**63 - 1, description="only while this run is open")


class InvitationPublic(BaseModel):
    id: int
    label: str
    role: str
    run_id: int | None
    created_by: int | None
    created_at: datetime
    expires_at: datetime
    revoked_at: datetime | None
    uses: int
    last_used_at: datetime | None
    state: str


class GuestPublic(BaseModel):
    """``/api/auth/me`` for a session opened by an invitation: a viewer with no account."""

    username: str
    role: str
    disabled: bool = False
    guest: bool = True
    invitation_id: int
    run_id: int | None
    expires_at: datetime

    @classmethod
    def of(cls, guest: invitations.Guest) -> GuestPublic:
        return cls(username=guest.username, role=guest.role, invitation_id=guest.invitation_id,
                   run_id=guest.run_id, expires_at=guest.expires_at)


class InvitationCreated(BaseModel):
    invitation: InvitationPublic
    token: str
    link: str


def _base_url(request: Request) -> str:
    """The app's own URL, under the proxy's scheme, host and sub-path when one forwards to it."""
    return str(request.base_url).rstrip("/")


@router.post("/api/invitations", response_model=InvitationCreated, status_code=status.HTTP_201_CREATED)
def create_invitation(body: InvitationCreate, request: Request, session: SessionDep, admin: AdminUser):
    created = invitations.create(session, admin, body.label, timedelta(hours=body.hours), body.run_id)
    return InvitationCreated(invitation=InvitationPublic(**invitations.describe(created.invitation)),
                             token=created.token, link=f"{_base_url(request)}/invite/{created.token}")


@router.get("/api/invitations", response_model=list[InvitationPublic])
def list_invitations(session: SessionDep, admin: AdminUser, all: bool = False):  # noqa: A002 - the query's name
    return invitations.list_invitations(session, include_ended=all)


@router.post("/api/invitations/{invitation_id}/revoke", response_model=InvitationPublic)
def revoke_invitation(invitation_id: InvitationId, session: SessionDep, admin: AdminUser):
    return invitations.revoke(session, admin, invitation_id)


def _page(title: str, body: str, status_code: int = 200, headers: dict | None = None) -> HTMLResponse:
    text = (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            '<meta name="viewport" content="width=device-width, initial-scale=1">'
            '<style>body{font-family:sans-serif;max-width:36em;margin:4em auto;padding:0 1em;line-height:1.5}'
            'button{font-size:1.1em;padding:.4em 1.2em}</style></head>'
            f'<body><h1>{html.escape(title)}</h1>{body}</body></html>')
    return HTMLResponse(text, status_code=status_code, headers={"cache-control": "no-store", **(headers or {})})


def _unusable_page(reason: str) -> HTMLResponse:
    code = status.HTTP_404_NOT_FOUND if reason.startswith(UNKNOWN_LINK) else status.HTTP_410_GONE
    return _page("Invitation not usable", f"<p>{html.escape(reason)}</p>", code)


def _throttle_key(token: str) -> str:
    return "invitation " + hash_token(token)[:16]


def _backing_off(request: Request, token: str) -> HTMLResponse | None:
    address = request.client.host if request.client else None
    wait_s = request.app.state.login_throttle.retry_after_s(_throttle_key(token), address)
    if wait_s <= 0:
        return None
    return _page("Too many attempts", "<p>Too many invitation links were refused from here: try again later.</p>",
                 status.HTTP_429_TOO_MANY_REQUESTS, {"Retry-After": retry_after_header(wait_s)})


@router.get("/invite/{token}", include_in_schema=False)
def invitation_page(token: InvitationToken, request: Request, session: SessionDep) -> HTMLResponse:
    """What the link offers, and the button that uses it; nothing changes here."""
    refusal = _backing_off(request, token)
    if refusal is not None:
        return refusal
    try:
        invitation = invitations.preview(session, token)
    except invitations.InvitationUnusable as exc:
        return _unusable_page(exc.reason)
    what = "the test in progress" if invitation.run_id is None else f"run {invitation.run_id} while it runs"
    until = invitation.expires_at.strftime("%Y-%m-%d %H:%M UTC")
    # The button's POST must carry this page's origin: under the app's usual "no-referrer"
    # a browser sends "Origin: null", which the same-origin check refuses.
    return _page("Watch the LBCB test", f"<p>This invitation for <strong>{html.escape(invitation.label)}</strong> "
                 f"lets you watch {html.escape(what)} (read-only) until {until}.</p>"
                 '<form method="post"><button type="submit">Watch</button></form>',
                 headers={"Referrer-Policy": "same-origin"})


@router.post("/invite/{token}", include_in_schema=False)
def use_invitation(token: InvitationToken, request: Request, session: SessionDep):
    """Open a viewer session by the invitation and go to the dashboard."""
    refusal = _backing_off(request, token)
    if refusal is not None:
        return refusal
    address = request.client.host if request.client else None
    settings = request.app.state.settings
    try:
        session_token, _guest = invitations.redeem(session, token, address,
                                                   lifetime=timedelta(hours=settings.session_hours))
    except invitations.InvitationUnusable as exc:
        request.app.state.login_throttle.failed(_throttle_key(token), address)
        return _unusable_page(exc.reason)
    response = RedirectResponse(f"{request.scope.get('root_path', '')}/", status_code=status.HTTP_303_SEE_OTHER)
    set_session_cookie(request, response, session_token, settings.session_hours)
    return response
