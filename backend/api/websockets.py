"""Websockets: telemetry subscriptions and JSON-RPC 2.0 commands.

``/ws/telemetry``: after ``{"signals": [...], "rate_hz": 20, "history_s": 10}``
(each bounded: :func:`backend.runtime.telemetry.parse_subscription`) the server
sends one ``history`` message (from the sample ring, so a chart is seeded when
a page opens or reloads; computed off the event loop, a few at a time, and
refused with 1013 when too many wait), then ``sample`` messages at the rate.
A slow client's queue is coalesced, a client that stays behind is closed
(code 1013), and so is one that reads nothing for ``SEND_TIMEOUT_S``, so its
handler does not wait on it forever; nobody else slows down.
``/ws/commands``: JSON-RPC 2.0 requests mapped to worker commands with the
role and control checks of :mod:`backend.api.commands`; ``estop`` and
``fault_reset`` take their own path (:mod:`backend.api.estop`): neither waits
behind other requests nor on the database.
A frame that is no request (binary, not JSON, nested deeper than a REST body
may be) gets a JSON-RPC error reply and the socket lives on; on
``/ws/telemetry`` such a first message gets an error and the close (1003).
Both need a session token (the session cookie, an ``Authorization`` header, or
``?token=``, which :mod:`backend.api.token_redaction` keeps out of the logs)
and a same-origin page. The session is looked up without touching the
database on the event loop (:mod:`backend.api.session_cache`); a telemetry
socket whose session ends (logout, expiry, a revoked invitation) is closed
with 1008 once the cache's background refresh sees it (within its 10 s).
A session has at most :data:`backend.api.socket_quota.MAX_SOCKETS_PER_SESSION`
sockets open, telemetry and commands together; one more is closed with 1013
and a reason before anything else is done. A telemetry subscription is made
with its session and role, which decide its share of the hub's message budget
(:func:`backend.runtime.telemetry.fair_shares`: fair per session, operators
first), so one viewer's sockets cannot slow anybody else's telemetry.
"""

from __future__ import annotations

import asyncio
import json
import re
from datetime import timedelta
from urllib.parse import urlparse

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from backend.api import errors, socket_quota
from backend.api.commands import execute
from backend.api.deps import token_from
from backend.api.estop import DIRECT_METHODS, EstopRefused
from backend.api.schemas import MAX_JSON_DEPTH, check_json
from backend.core.security import hash_token
from backend.runtime.telemetry import DROPPED, HistoryBusy, parse_subscription
from backend.services import auth

router = APIRouter()

# JSON-RPC 2.0 error codes; -32000..-32099 are the server's own (backend.api.errors has the rest).
PARSE_ERROR, INVALID_REQUEST, INVALID_PARAMS = -32700, -32600, -32602
FORBIDDEN, SESSION_ENDED = errors.FORBIDDEN, -32005
SEND_TIMEOUT_S = 15.0     # a telemetry client that takes nothing for this long is closed
TRY_AGAIN_LATER = 1013
POLICY_VIOLATION = 1008
# A request's params may nest as deep as a REST body (backend.api.schemas), one level under the request.
MAX_MESSAGE_DEPTH = MAX_JSON_DEPTH + 1
# A string (skipped whole, terminated or not, so a scan is linear) or a bracket.
_NESTING_TOKENS = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*(?:"|\Z)|[\[\]{}]', re.DOTALL)


def _origin_allowed(websocket: WebSocket) -> bool:
    origin = websocket.headers.get("origin")
    if origin is None:                              # not a browser page
        return True
    settings = websocket.app.state.settings
    return urlparse(origin).netloc == websocket.headers.get("host") or origin in settings.allowed_origins


def socket_token(websocket: WebSocket) -> str | None:
    return websocket.query_params.get("token") or token_from(websocket.headers, websocket.cookies)


async def authenticate_socket(websocket: WebSocket, role: str):
    """The user behind the socket, or None after closing it (1008: policy)."""
    if not _origin_allowed(websocket):
        await websocket.close(code=1008, reason="origin not allowed")
        return None
    user = await websocket.app.state.estop_path.sessions.resolve(socket_token(websocket))
    if user is None or not auth.has_role(user, role):
        await websocket.close(code=1008, reason="log in first" if user is None else f"needs {role}")
        return None
    return user


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    user = await authenticate_socket(websocket, "viewer")
    if user is None:
        return
    token = socket_token(websocket)
    async with socket_quota.session_slot(websocket, token) as admitted:
        if admitted:
            await websocket.accept()
            await _stream_telemetry(websocket, user, token)


async def _stream_telemetry(websocket: WebSocket, user, token: str) -> None:
    # ?box=B: that box of the station's telemetry; box A's by default (one box: its only one).
    try:
        hub = websocket.app.state.station.box(websocket.query_params.get("box", "A")).telemetry
    except KeyError as exc:
        await websocket.send_json({"type": "error", "message": str(exc.args[0])})
        await websocket.close(code=1003)
        return
    try:
        request = parse_subscription(_loads(await _receive_frame(websocket)))
    except (ValueError, TypeError) as exc:           # a binary frame, not JSON, nested too deep, out of bounds
        await websocket.send_json({"type": "error", "message": str(exc)})
        await websocket.close(code=1003)
        return
    except WebSocketDisconnect:
        return
    try:
        history = await hub.history_text(request.signals, request.history_s)
    except HistoryBusy as exc:
        await websocket.send_json({"type": "error", "message": str(exc)})
        await websocket.close(code=TRY_AGAIN_LATER, reason="busy: try again")
        return
    sessions, session_key = websocket.app.state.estop_path.sessions, hash_token(token)
    # The session's share of the messages, whatever its sockets ask, and its role's
    # place (operators first); one session's sockets also count once among the watchers.
    subscription = hub.subscribe(request.signals, request.rate_hz, session=session_key, role=user.role)
    watchers = websocket.app.state.watchers        # who, for the dashboard (backend.runtime.watchers)
    watchers.join(session_key, user.username, user.invitation_id)
    try:
        await websocket.send_text(history)
        while True:
            sessions.keep_fresh(token)           # an open dashboard keeps its e-stop free of the database
            if sessions.cached(token) == (True, None):
                # Logged out, expired, disabled or its invitation revoked: the refresh just saw it.
                await websocket.close(code=POLICY_VIOLATION, reason="session ended")
                return
            # No timeout task per message (asyncio.wait_for makes one): a dropped
            # subscriber's queue ends with DROPPED, and asyncio.timeout is a deadline only.
            message = await subscription.queue.get()
            if message is DROPPED:
                await websocket.close(code=TRY_AGAIN_LATER, reason="too slow: dropped")
                return
            try:
                async with asyncio.timeout(SEND_TIMEOUT_S):
                    await websocket.send_text(message)
            except TimeoutError:
                # Not reading at all: close (1013, or an abort if even the
                # close frame does not get through in time) and end the handler.
                await asyncio.wait_for(websocket.close(code=TRY_AGAIN_LATER, reason="too slow: not reading"),
                                       SEND_TIMEOUT_S)
                return
    except (WebSocketDisconnect, RuntimeError, TimeoutError):
        pass
    finally:
        hub.unsubscribe(subscription)
        watchers.leave(session_key)


def _error(request_id, code: int, message: str) -> dict:
    return {"jsonrpc": "2.0", "id": request_id, "error": {"code": code, "message": message}}


async def _receive_frame(websocket: WebSocket) -> str | None:
    """The next frame's text, None for a binary frame; WebSocketDisconnect when the client has gone."""
    message = await websocket.receive()
    if message["type"] == "websocket.disconnect":
        raise WebSocketDisconnect(message.get("code", 1000), message.get("reason"))
    return message.get("text")


def _loads(text: str | None):
    """The JSON in a text frame; ValueError for a binary frame, text that is not JSON, or
    arrays and objects nested deeper than :data:`MAX_MESSAGE_DEPTH` (json.loads would
    recurse once per level: a 60 KB frame of ``[`` is a RecursionError)."""
    if text is None:
        raise ValueError("a binary frame: send JSON as a text frame")
    if text.count("[") + text.count("{") > MAX_MESSAGE_DEPTH:      # else it cannot be deeper
        depth = 0
        for token in _NESTING_TOKENS.finditer(text):
            bracket = token.group()
            if bracket in ("[", "{"):
                depth += 1
                if depth > MAX_MESSAGE_DEPTH:
                    raise ValueError(f"JSON nested deeper than {MAX_MESSAGE_DEPTH} levels")
            elif bracket in ("]", "}"):
                depth -= 1
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc}") from None


def _parse(text: str | None) -> tuple[dict | None, dict | None]:
    """``(request, None)`` for a well-formed JSON-RPC 2.0 request, else ``(None, error reply)``:
    a parse error for a binary frame, text that is not JSON or JSON nested too deep."""
    try:
        message = _loads(text)
    except ValueError as exc:
        return None, _error(None, PARSE_ERROR, str(exc))
    if not isinstance(message, dict) or message.get("jsonrpc") != "2.0" \
            or not isinstance(message.get("method"), str):
        return None, _error(message.get("id") if isinstance(message, dict) else None, INVALID_REQUEST,
                            "a JSON-RPC 2.0 request has jsonrpc '2.0' and a string method")
    if not isinstance(message.get("params", {}), dict):
        return None, _error(message.get("id"), INVALID_PARAMS, "params must be an object")
    return message, None


@router.websocket("/ws/commands")
async def commands(websocket: WebSocket) -> None:
    if await authenticate_socket(websocket, "viewer") is None:
        return
    await websocket.accept()
    state = websocket.app.state
    token = socket_token(websocket)
    if not await socket_quota.admit(websocket, token):        # closed: the session has too many open
        return
    try:
        while True:
            request, reply = _parse(await _receive_frame(websocket))
            state.estop_path.sessions.keep_fresh(token)
            if request is not None and request["method"] in DIRECT_METHODS:
                reply = await _direct(state, token, request)
            elif request is not None:
                reply = await run_in_threadpool(_rpc, state, token, request)
            await websocket.send_json(reply)
            if reply.get("error", {}).get("code") == SESSION_ENDED:
                await websocket.close(code=1008, reason="session ended")
                return
    except WebSocketDisconnect:
        pass
    finally:
        socket_quota.release(websocket, token)


async def _direct(state, token: str, request: dict) -> dict:
    """``estop`` or ``fault_reset`` by their own path (:mod:`backend.api.estop`): the session
    from the cache, never the database's write lock nor the shared threadpool."""
    request_id, params = request.get("id"), request.get("params", {})
    if request["method"] == "fault_reset":     # an e-stop's parameters are ignored, never refused
        try:
            check_json(params)                  # the bounds of REST bodies
        except ValueError as exc:
            return _error(request_id, INVALID_PARAMS, str(exc))
    path = state.estop_path
    try:
        if request["method"] == "estop":
            result = await path.estop(token)
        else:
            result = await path.fault_reset(token, params)
    except EstopRefused as exc:
        code = SESSION_ENDED if exc.status_code == 401 else FORBIDDEN
        message = "the session has ended: log in again" if code == SESSION_ENDED else str(exc)
        return _error(request_id, code, message)
    except Exception as exc:  # noqa: BLE001 - every error is an answer; backend.api.errors maps it
        return _error(request_id, *errors.rpc_error(exc))
    return {"jsonrpc": "2.0", "id": request_id, "result": result}


def _rpc(state, token: str, request: dict) -> dict:
    """Any method but :data:`DIRECT_METHODS`, in the threadpool: the session from the
    database, then :func:`execute`."""
    request_id = request.get("id")
    with state.sessionmaker() as session:
        # The session is checked for every command: a user logged out, disabled
        # or demoted since the socket opened loses it at once.
        idle_timeout = timedelta(minutes=state.settings.session_idle_minutes)
        user = auth.resolve(session, token, idle_timeout=idle_timeout)
        if user is None:
            return _error(request_id, SESSION_ENDED, "the session has ended: log in again")
        params = request.get("params", {})
        try:
            check_json(params)              # the bounds of REST bodies: finite, short lists and strings
        except ValueError as exc:
            return _error(request_id, INVALID_PARAMS, str(exc))
        try:
            result = execute(session, state.bridge, user, request["method"], params, activities=state.step_store)
        except Exception as exc:  # noqa: BLE001 - every error is an answer; backend.api.errors maps it
            return _error(request_id, *errors.rpc_error(exc))
    return {"jsonrpc": "2.0", "id": request_id, "result": result}
