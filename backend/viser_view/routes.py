"""``/viser/``: viser's client page, and ``/viser``: its websocket, relayed to viser behind the login.

- ``GET /viser/`` answers viser's whole client (one file,
  ``viser/client/build/index.html`` from the installed package) to a logged-in
  session only. Without one, a browser asking for a page (``Accept: text/html``)
  is sent to the dashboard's login (303 to ``/#/view3d``, which shows the login
  and then the 3D view); any other client gets 401. The dashboard shows the page
  in an ``<iframe>``, so this page alone may be framed by the backend's own pages
  (``X-Frame-Options: SAMEORIGIN``, ``frame-ancestors 'self'``); every other
  response keeps ``DENY`` (:mod:`backend.api.security`).
- The client opens its websocket at ``/viser`` (its page's path without the
  trailing ``/``). The socket gets the checks of the other websockets
  (:mod:`backend.api.websockets`: a session, a same-origin page; refused with
  1008 before it is accepted); the subprotocol the client asks for,
  ``viser-v<version>``, is echoed (a browser drops a socket whose subprotocol
  is not) and passed to viser, which closes a version it does not run (1002,
  passed on). With the 3D view's viewers all taken
  (:data:`~backend.viser_view.service.MAX_VIEWERS`) the socket is accepted and
  closed at once, 1013 with the reason. Otherwise it is relayed to viser on
  127.0.0.1 with a one-time ticket (:mod:`backend.viser_view.gate`).
- viser → browser: message by message, each at most
  :data:`MAX_SCENE_MESSAGE_BYTES` (a larger one ends the relay), at most
  :data:`SCENE_BYTES_PER_S` on average (above it the relay waits and viser's
  buffer coalesces the updates); a browser that reads nothing for
  :data:`SEND_TIMEOUT_S` is closed.
- browser → viser: only what a viewer needs to look, the camera and its own
  display controls, checked and encoded again
  (:mod:`backend.viser_view.message_filter`); at most
  :data:`BROWSER_MESSAGES_PER_S` on average (above it dropped). Every other
  message is dropped and counted (``ViserView.refused``); a socket whose
  refusals pass :data:`REFUSALS_BURST` (refilled at :data:`REFUSALS_PER_S`) is
  closed, 1008. A browser frame above 64 KiB closes the socket (1009,
  :mod:`backend.api.body_limit`).
- A socket whose session ends (logged out, expired, user disabled) is closed
  with 1008 within :data:`SESSION_CHECK_S` plus the session cache's 10 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from pathlib import Path

import viser
from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect, status
from fastapi.responses import FileResponse, RedirectResponse
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from backend.api import socket_quota
from backend.api.deps import SessionDep, current_user
from backend.api.websockets import authenticate_socket as authenticate
from backend.api.websockets import socket_token as token_of
from backend.services import auth
from backend.viser_view.message_filter import Refused, screen
from backend.viser_view.rate_cap import TokenBucket

log = logging.getLogger(__name__)
router = APIRouter(tags=["3d view"])

CLIENT_PAGE = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
LOGIN_PAGE = "/#/view3d"                       # the dashboard shows its login there, then the 3D view
MAX_SCENE_MESSAGE_BYTES = 4 * 1024 * 1024    # viser → browser; the rig's scene is primitives, KiB in all
SCENE_BYTES_PER_S = 4 * 1024 * 1024          # viser → browser on average; the updates are ~100 KB/s
BROWSER_MESSAGES_PER_S = 60.0                # browser → viser on average: the camera comes at 50/s at most
BROWSER_MESSAGES_BURST = 120
REFUSALS_PER_S = 1.0                         # refused messages a socket may keep sending on average
REFUSALS_BURST = 50
SEND_TIMEOUT_S = 15.0                          # a browser taking nothing for this long is closed
CONNECT_TIMEOUT_S = 5.0
SESSION_CHECK_S = 5.0                          # how often an open socket's session is checked again
FRAMEABLE_BY_OWN_PAGES = {"X-Frame-Options": "SAMEORIGIN", "Content-Security-Policy": "frame-ancestors 'self'",
                          "Cache-Control": "private, no-cache"}
POLICY_VIOLATION, UNEXPECTED, TRY_AGAIN_LATER = 1008, 1011, 1013


@router.get("/viser/", include_in_schema=False, response_model=None)
def client_page(request: Request, session: SessionDep) -> FileResponse | RedirectResponse:
    """viser's client, for a logged-in session; a browser without one goes to the login."""
    try:
        user = current_user(request, session)
    except HTTPException:
        if "text/html" not in request.headers.get("accept", ""):
            raise                                   # an API client: 401
        root = request.scope.get("root_path", "").rstrip("/")
        return RedirectResponse(root + LOGIN_PAGE, status_code=status.HTTP_303_SEE_OTHER)
    if not auth.has_role(user, "viewer"):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "this needs the viewer role")
    if getattr(request.app.state, "viser_view", None) is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the 3D view is not running")
    return FileResponse(CLIENT_PAGE, media_type="text/html; charset=utf-8", headers=FRAMEABLE_BY_OWN_PAGES)


@router.websocket("/viser")
async def scene_socket(websocket: WebSocket) -> None:
    """The viser client's websocket, relayed to the viser server after the session and Origin checks."""
    if await authenticate(websocket, "viewer") is None:
        return
    view = getattr(websocket.app.state, "viser_view", None)
    if view is None:
        await websocket.close(code=TRY_AGAIN_LATER, reason="the 3D view is not running")
        return
    # The browser's viser-v<version> goes to viser unchanged (viser closes a version it
    # does not run with 1002, passed on); a client asking none speaks this one.
    asked = next((p for p in websocket.scope.get("subprotocols", ()) if p.startswith("viser-v")), None)
    # One of the session's socket slots (backend.api.socket_quota), then a seat among the viewers.
    async with socket_quota.session_slot(websocket, token_of(websocket), asked) as admitted:
        if not admitted:
            return
        ticket = view.take_seat()
        if ticket is None:
            await websocket.accept(subprotocol=asked)        # accepted, so the browser sees the reason
            await websocket.close(code=TRY_AGAIN_LATER,
                                  reason=f"the 3D view has its {view.max_viewers} viewers: try again later")
            return
        try:
            await _relay(websocket, view, ticket, asked)
        finally:
            view.leave(ticket)


async def _relay(websocket: WebSocket, view, ticket: str, asked: str | None) -> None:
    """Relay the socket to viser both ways until either side goes or the session ends."""
    try:
        upstream = await connect(f"ws://127.0.0.1:{view.port}", subprotocols=[asked or view.protocol],
                                 additional_headers=view.gate.headers(ticket),
                                 max_size=MAX_SCENE_MESSAGE_BYTES, compression=None,
                                 open_timeout=CONNECT_TIMEOUT_S)
    except (OSError, InvalidHandshake, TimeoutError):
        await websocket.close(code=TRY_AGAIN_LATER, reason="the 3D view is not answering")
        return
    await websocket.accept(subprotocol=asked)          # echoed, or the browser drops the socket
    async with upstream:
        session = asyncio.create_task(_session_ends(websocket))
        inbound = asyncio.create_task(_browser_to_viser(websocket, upstream, view, ticket))
        relays = [inbound, asyncio.create_task(_viser_to_browser(websocket, upstream)), session]
        _, pending = await asyncio.wait(relays, return_when=asyncio.FIRST_COMPLETED)
        for relay in pending:
            relay.cancel()
        await asyncio.gather(*relays, return_exceptions=True)
    ended = session.done() and not session.cancelled() and session.exception() is None
    refusing = inbound.done() and not inbound.cancelled() and inbound.exception() is None and inbound.result()
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):
        if ended:
            await websocket.close(code=POLICY_VIOLATION, reason="the session has ended: log in again")
        elif refusing:
            await websocket.close(code=POLICY_VIOLATION, reason="too many messages refused")
        else:
            await websocket.close(code=_browser_close_code(upstream.close_code))


async def _session_ends(websocket: WebSocket) -> None:
    """Return once the socket's session has ended (logged out, expired, user disabled), checked
    every :data:`SESSION_CHECK_S` through the session cache (:mod:`backend.api.session_cache`)."""
    sessions, token = websocket.app.state.estop_path.sessions, token_of(websocket)
    while True:
        await asyncio.sleep(SESSION_CHECK_S)
        user = await sessions.resolve(token)
        if user is None or not auth.has_role(user, "viewer"):
            return


async def _browser_to_viser(websocket: WebSocket, upstream, view, ticket: str) -> bool:
    """The browser's messages viser may have (each ≤ 64 KiB: the body limit), until either
    side goes (False) or the browser has sent too many refused ones (True)."""
    rate = TokenBucket(BROWSER_MESSAGES_PER_S, BROWSER_MESSAGES_BURST)
    refusals = TokenBucket(REFUSALS_PER_S, REFUSALS_BURST)
    control_of = lambda uuid: view.display_control(ticket, uuid)    # noqa: E731 - this client's own only
    with contextlib.suppress(WebSocketDisconnect, ConnectionClosed):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return False
            try:
                if not rate.take():
                    raise Refused("rate")
                passed = screen(message.get("bytes"), control_of)      # None: a text frame
            except Refused as refused:
                view.refused[refused.reason] += 1
                if not refusals.take():
                    log.warning("a 3D viewer was closed: too many refused messages (the last: %s)",
                                refused.reason)
                    return True
                continue
            await upstream.send(passed)
    return False


async def _viser_to_browser(websocket: WebSocket, upstream) -> None:
    """viser's messages to the browser, until either side goes or the browser stops reading."""
    rate = TokenBucket(SCENE_BYTES_PER_S, MAX_SCENE_MESSAGE_BYTES)
    with contextlib.suppress(WebSocketDisconnect, ConnectionClosed, RuntimeError, TimeoutError):
        async for data in upstream:
            delay = rate.wait_for(len(data))
            if delay:
                await asyncio.sleep(delay)
            async with asyncio.timeout(SEND_TIMEOUT_S):
                if isinstance(data, bytes):
                    await websocket.send_bytes(data)
                else:
                    await websocket.send_text(data)


def _browser_close_code(viser_code: int | None) -> int:
    """viser's close code passed on when a browser may be sent it (e.g. 1002 on a version
    mismatch, 1009 for a message above the cap), 1000 for a normal end, 1011 otherwise."""
    if viser_code is None or viser_code == 1000:
        return 1000
    if 1000 < viser_code <= 4999 and viser_code not in (1005, 1006, 1015):
        return viser_code
    return UNEXPECTED
