"""Open websockets per login session, capped, so one session cannot take the server's sockets.

A websocket holds one of its session's ``MAX_SOCKETS_PER_SESSION`` slots while
it is open: :func:`admit` takes it and :func:`release` gives it back, or
:func:`session_slot` does both around a block (``/ws/telemetry`` and
``/ws/commands`` in :mod:`backend.api.websockets`; any other socket behind the
login, such as the 3D view's ``/viser``, the same way). A dashboard tab opens
at most three at once (the shell's telemetry, ``/ws/commands``, and either the
monitoring page's telemetry or the 3D view), and a page that reconnects may
briefly hold its old socket beside the new one: eight leave room for two tabs
of one login. A socket over the cap is accepted only to be closed at once with
1013 (try again later) and a reason saying why, before any other work; 1013,
not 1008, since the dashboard takes a 1008 for a session that ended and would
log out.

Counted per session token hash, in memory, on the event loop only (no lock);
each app has its own count (:func:`quota_of`).
"""

from __future__ import annotations

import contextlib
from collections.abc import AsyncIterator

from starlette.websockets import WebSocket, WebSocketState

from backend.core.security import hash_token

MAX_SOCKETS_PER_SESSION = 8
TRY_AGAIN_LATER = 1013


class SocketQuota:
    """Open sockets per session key, at most ``limit`` each."""

    def __init__(self, limit: int = MAX_SOCKETS_PER_SESSION):
        self.limit = limit
        self._open: dict[str, int] = {}

    def acquire(self, key: str) -> bool:
        """Take one of ``key``'s slots; False (nothing taken) when all are in use."""
        held = self._open.get(key, 0)
        if held >= self.limit:
            return False
        self._open[key] = held + 1
        return True

    def open_sockets(self, key: str) -> int:
        """How many sockets of ``key``'s session are open (the control watchdog asks)."""
        return self._open.get(key, 0)

    def release(self, key: str) -> None:
        """Give back a slot :meth:`acquire` took."""
        held = self._open.get(key, 0) - 1
        if held > 0:
            self._open[key] = held
        else:
            self._open.pop(key, None)


def quota_of(app) -> SocketQuota:
    """The app's quota, made on first use."""
    quota = getattr(app.state, "socket_quota", None)
    if quota is None:
        quota = app.state.socket_quota = SocketQuota()
    return quota


async def admit(websocket: WebSocket, token: str, subprotocol: str | None = None) -> bool:
    """Take a slot of ``token``'s session for ``websocket``; when none is free, close the
    socket (1013, with the reason; accepted first if need be, with ``subprotocol`` echoed,
    so the client sees it) and return False. Each True needs a :func:`release` when the
    socket ends."""
    quota = quota_of(websocket.app)
    if quota.acquire(hash_token(token)):
        return True
    if websocket.application_state == WebSocketState.CONNECTING:
        await websocket.accept(subprotocol=subprotocol)
    await websocket.close(code=TRY_AGAIN_LATER,
                          reason=f"too many sockets open for this login (at most {quota.limit}); close a tab")
    return False


def release(websocket: WebSocket, token: str) -> None:
    """Give back the slot :func:`admit` took for ``websocket``."""
    quota_of(websocket.app).release(hash_token(token))


@contextlib.asynccontextmanager
async def session_slot(websocket: WebSocket, token: str,
                       subprotocol: str | None = None) -> AsyncIterator[bool]:
    """:func:`admit` for the block, :func:`release` after it: ``async with session_slot(ws, token)
    as admitted:`` and return at once when not ``admitted`` (the socket is closed already)."""
    admitted = await admit(websocket, token, subprotocol)
    try:
        yield admitted
    finally:
        if admitted:
            release(websocket, token)
