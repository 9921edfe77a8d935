"""Websockets: telemetry subscriptions and JSON-RPC 2.0 commands.

``/ws/telemetry``: after ``{"signals": [...], "rate_hz": 20, "history_s": 10}``
the server sends one ``history`` message (from the sample ring, so a chart is
seeded when a page opens or reloads), then ``sample`` messages at the rate.
A slow client's queue is coalesced, a client that stays behind is closed
(code 1013), and so is one that reads nothing for ``SEND_TIMEOUT_S``, so its
handler does not wait on it forever; nobody else slows down.
``/ws/commands``: JSON-RPC 2.0 requests mapped to worker commands with the
role and control checks of :mod:`backend.api.commands`. Both need a session token (``?token=``, the
session cookie, or an ``Authorization`` header) and a same-origin page.
"""

from __future__ import annotations

import asyncio
import json
from urllib.parse import urlparse

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from starlette.concurrency import run_in_threadpool

from backend.api.commands import CommandRefused, execute
from backend.api.deps import token_from
from backend.runtime.bridge import WorkerUnavailable
from backend.runtime.telemetry import validate_subscription
from backend.services import auth
from control_worker.worker.client import WorkerError

router = APIRouter()

# JSON-RPC 2.0 error codes; -32000..-32099 are the server's own.
PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS = -32700, -32600, -32601, -32602
FORBIDDEN, NOT_IN_CONTROL, WORKER_REFUSED, WORKER_UNAVAILABLE = -32001, -32002, -32003, -32004
SESSION_ENDED = -32005
_REFUSAL_CODES = {404: METHOD_NOT_FOUND, 403: FORBIDDEN, 409: NOT_IN_CONTROL}
SEND_TIMEOUT_S = 15.0     # a telemetry client that takes nothing for this long is closed


def _origin_allowed(websocket: WebSocket) -> bool:
    origin = websocket.headers.get("origin")
    if origin is None:                              # not a browser page
        return True
    settings = websocket.app.state.settings
    return urlparse(origin).netloc == websocket.headers.get("host") or origin in settings.allowed_origins


async def _authenticate(websocket: WebSocket, role: str):
    """The user behind the socket, or None after closing it (1008: policy)."""
    if not _origin_allowed(websocket):
        await websocket.close(code=1008, reason="origin not allowed")
        return None
    token = websocket.query_params.get("token") or token_from(websocket.headers, websocket.cookies)
    with websocket.app.state.sessionmaker() as session:
        user = auth.resolve(session, token) if token else None
        if user is not None:
            session.expunge(user)
    if user is None or not auth.has_role(user, role):
        await websocket.close(code=1008, reason="log in first" if user is None else f"needs {role}")
        return None
    return user


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    if await _authenticate(websocket, "viewer") is None:
        return
    await websocket.accept()
    hub = websocket.app.state.telemetry
    try:
        request = await websocket.receive_json()
        signals, rate = validate_subscription(request.get("signals"), request.get("rate_hz", 20.0))
        history_s = float(request.get("history_s", 10.0))
        if not 0.0 <= history_s <= 60.0:                  # NaN fails too
            raise ValueError("history_s must be between 0 and 60 s")
    except (ValueError, TypeError, AttributeError, json.JSONDecodeError) as exc:
        await websocket.send_json({"type": "error", "message": str(exc)})
        await websocket.close(code=1003)
        return
    except WebSocketDisconnect:
        return
    subscription = hub.subscribe(signals, rate)
    try:
        await websocket.send_json(await run_in_threadpool(hub.history, signals, history_s))
        while True:
            try:
                message = await asyncio.wait_for(subscription.queue.get(), timeout=1.0)
            except TimeoutError:
                if subscription.dropped:
                    await websocket.close(code=1013, reason="too slow: dropped")
                    return
                continue
            try:
                await asyncio.wait_for(websocket.send_json(message), SEND_TIMEOUT_S)
            except TimeoutError:
                # Not reading at all: close (1013, or an abort if even the
                # close frame does not get through in time) and end the handler.
                await asyncio.wait_for(websocket.close(code=1013, reason="too slow: not reading"),
                                       SEND_TIMEOUT_S)
                return
    except (WebSocketDisconnect, RuntimeError, TimeoutError):
        pass
    finally:
        hub.unsubscribe(subscription)


def _error(request_id, code: int, message: str) -> dict:
    return {"jsonrpc": "2.0", "id": request_id, "error": {"code": code, "message": message}}


@router.websocket("/ws/commands")
async def commands(websocket: WebSocket) -> None:
    user = await _authenticate(websocket, "viewer")
    if user is None:
        return
    await websocket.accept()
    state = websocket.app.state
    token = websocket.query_params.get("token") or token_from(websocket.headers, websocket.cookies)
    try:
        while True:
            text = await websocket.receive_text()
            reply = await run_in_threadpool(_rpc, state, token, text)
            await websocket.send_json(reply)
            if reply.get("error", {}).get("code") == SESSION_ENDED:
                await websocket.close(code=1008, reason="session ended")
                return
    except WebSocketDisconnect:
        pass


def _rpc(state, token: str, text: str) -> dict:
    try:
        message = json.loads(text)
    except json.JSONDecodeError as exc:
        return _error(None, PARSE_ERROR, f"not JSON: {exc}")
    if not isinstance(message, dict) or message.get("jsonrpc") != "2.0" \
            or not isinstance(message.get("method"), str):
        return _error(message.get("id") if isinstance(message, dict) else None, INVALID_REQUEST,
                      "a JSON-RPC 2.0 request has jsonrpc '2.0' and a string method")
    request_id, params = message.get("id"), message.get("params", {})
    if not isinstance(params, dict):
        return _error(request_id, INVALID_PARAMS, "params must be an object")
    with state.sessionmaker() as session:
        # The session is checked for every command: a user logged out, disabled
        # or demoted since the socket opened loses it at once.
        user = auth.resolve(session, token)
        if user is None:
            return _error(request_id, SESSION_ENDED, "the session has ended: log in again")
        try:
            result = execute(session, state.bridge, user, message["method"], params)
        except CommandRefused as exc:
            return _error(request_id, _REFUSAL_CODES[exc.code], str(exc))
        except (WorkerUnavailable, TimeoutError) as exc:
            return _error(request_id, WORKER_UNAVAILABLE, str(exc))
        except WorkerError as exc:
            code = INVALID_PARAMS if exc.code == "invalid-params" else WORKER_REFUSED
            return _error(request_id, code, str(exc))
    return {"jsonrpc": "2.0", "id": request_id, "result": result}
