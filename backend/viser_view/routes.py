"""``/viser/``: viser's client page, and ``/viser``: its websocket, proxied to viser behind the login.

- ``GET /viser/`` answers viser's whole client (one file,
  ``viser/client/build/index.html`` from the installed package) to a logged-in
  session only (401 otherwise). The dashboard shows it in an ``<iframe>``, so
  this page alone may be framed by the backend's own pages
  (``X-Frame-Options: SAMEORIGIN``, ``frame-ancestors 'self'``); every other
  response keeps ``DENY`` (:mod:`backend.api.security`).
- The client opens its websocket at ``/viser`` (its page's path without the
  trailing ``/``). The socket gets the checks of the other websockets
  (:mod:`backend.api.websockets`: a session, a same-origin page; refused with
  1008 before it is accepted); the subprotocol the client asks for,
  ``viser-v<version>``, is echoed (a browser drops a socket whose subprotocol
  is not) and passed to viser, which closes a version it does not run (1002,
  passed on). Then the socket is relayed both ways, message by message, to the
  viser server on 127.0.0.1. Bounded like the rest of the backend: a browser message
  above 64 KiB closes the socket (1009, :mod:`backend.api.body_limit`), a viser
  message above :data:`MAX_SCENE_MESSAGE_BYTES` ends the relay, and a browser
  that reads nothing for :data:`SEND_TIMEOUT_S` is closed. A socket whose
  session ends (logged out, expired, user disabled) is closed with 1008 within
  :data:`SESSION_CHECK_S` plus the session cache's 10 s.
"""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import viser
from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect, status
from fastapi.responses import FileResponse
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from backend.api.deps import ViewerUser
from backend.api.websockets import authenticate_socket as authenticate
from backend.api.websockets import socket_token as token_of
from backend.services import auth

router = APIRouter(tags=["3d view"])

CLIENT_PAGE = Path(viser.__file__).resolve().parent / "client" / "build" / "index.html"
MAX_SCENE_MESSAGE_BYTES = 4 * 1024 * 1024    # viser → browser; the rig's scene is primitives, KiB in all
SEND_TIMEOUT_S = 15.0                          # a browser taking nothing for this long is closed
CONNECT_TIMEOUT_S = 5.0
SESSION_CHECK_S = 5.0                          # how often an open socket's session is checked again
FRAMEABLE_BY_OWN_PAGES = {"X-Frame-Options": "SAMEORIGIN", "Content-Security-Policy": "frame-ancestors 'self'",
                          "Cache-Control": "private, no-cache"}
POLICY_VIOLATION, UNEXPECTED, TRY_AGAIN_LATER = 1008, 1011, 1013


@router.get("/viser/", include_in_schema=False)
def client_page(request: Request, user: ViewerUser) -> FileResponse:
    """viser's client, for a logged-in session (401 without one)."""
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
    try:
        upstream = await connect(f"ws://127.0.0.1:{view.port}", subprotocols=[asked or view.protocol],
                                 max_size=MAX_SCENE_MESSAGE_BYTES, compression=None,
                                 open_timeout=CONNECT_TIMEOUT_S)
    except (OSError, InvalidHandshake, TimeoutError):
        await websocket.close(code=TRY_AGAIN_LATER, reason="the 3D view is not answering")
        return
    await websocket.accept(subprotocol=asked)          # echoed, or the browser drops the socket
    async with upstream:
        session = asyncio.create_task(_session_ends(websocket))
        relays = [asyncio.create_task(_browser_to_viser(websocket, upstream)),
                  asyncio.create_task(_viser_to_browser(websocket, upstream)), session]
        _, pending = await asyncio.wait(relays, return_when=asyncio.FIRST_COMPLETED)
        for relay in pending:
            relay.cancel()
        await asyncio.gather(*relays, return_exceptions=True)
    ended = session.done() and not session.cancelled() and session.exception() is None
    with contextlib.suppress(RuntimeError, WebSocketDisconnect):
        if ended:
            await websocket.close(code=POLICY_VIOLATION, reason="the session has ended: log in again")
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


async def _browser_to_viser(websocket: WebSocket, upstream) -> None:
    """Browser messages (each ≤ 64 KiB: the body limit) to viser, until either side goes."""
    with contextlib.suppress(WebSocketDisconnect, ConnectionClosed):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            data = message.get("bytes")
            await upstream.send(data if data is not None else message.get("text", ""))


async def _viser_to_browser(websocket: WebSocket, upstream) -> None:
    """viser's messages to the browser, until either side goes or the browser stops reading."""
    with contextlib.suppress(WebSocketDisconnect, ConnectionClosed, RuntimeError, TimeoutError):
        async for data in upstream:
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
