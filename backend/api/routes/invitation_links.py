"""The pages of an invitation link (:mod:`backend.services.invitations`).

- ``GET /invite/<token>``: a page saying who is invited to watch what, until
  when, with a "Watch" button; it changes nothing, so a link preview uses
  nothing. ``POST /invite/<token>`` (the button): opens the viewer session
  (cookie as for a login) and redirects to the dashboard. A link that opens
  nothing (expired, revoked, its run ended, unknown) answers a short page in
  words, status 410 (404 unknown); never a traceback.
  A usable link always opens, whatever failed logins or refused links came
  from the same address. Refused links are counted per address on their own
  (:mod:`backend.core.login_throttle`): past an allowance, a further refused
  link from there is answered 429 and not audited, so that a flood of made-up
  links cannot fill the audit log.

These are pages for a person, not JSON: they answer a refusal with a page of
their own, so (like ``auth.py``'s login) they catch the domain error here
instead of leaving it to ``backend.api.errors``.
"""

from __future__ import annotations

import html
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, Path, Request, status
from fastapi.responses import HTMLResponse, RedirectResponse

from backend.api.deps import SessionDep, set_session_cookie
from backend.core.login_throttle import retry_after_header
from backend.services import invitations

router = APIRouter(tags=["invitations"])

InvitationToken = Annotated[str, Path(min_length=16, max_length=100, pattern=r"^[A-Za-z0-9_-]+$")]
UNKNOWN_LINK = "This invitation link is not known here"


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


def _too_many_refused(wait_s: float) -> HTMLResponse:
    return _page("Too many attempts", "<p>Too many invitation links were refused from here: try again later.</p>",
                 status.HTTP_429_TOO_MANY_REQUESTS, {"Retry-After": retry_after_header(wait_s)})


@router.get("/invite/{token}", include_in_schema=False)
def invitation_page(token: InvitationToken, request: Request, session: SessionDep) -> HTMLResponse:
    """What the link offers, and the button that uses it; nothing changes here."""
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
    address = request.client.host if request.client else None
    settings, refusals = request.app.state.settings, request.app.state.login_throttle.invitation_refusals
    wait_s = refusals.retry_after_s(address)
    if wait_s > 0:
        try:                            # checked without the audit event a refusal writes
            invitations.preview(session, token)
        except invitations.InvitationUnusable:
            return _too_many_refused(wait_s)
    try:
        session_token, _guest = invitations.redeem(session, token, address,
                                                   lifetime=timedelta(hours=settings.session_hours))
    except invitations.InvitationUnusable as exc:
        refusals.failed(address)
        return _unusable_page(exc.reason)
    response = RedirectResponse(f"{request.scope.get('root_path', '')}/", status_code=status.HTTP_303_SEE_OTHER)
    set_session_cookie(request, response, session_token, settings.session_hours)
    return response
