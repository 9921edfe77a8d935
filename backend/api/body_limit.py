"""Request bodies and websocket messages capped at :data:`MAX_BODY_BYTES` (64 KiB).

An ASGI middleware around the whole application. An HTTP request declaring a
larger ``Content-Length`` is answered 413 before anything reads it; a body
without one (chunked) is counted as it arrives and answered 413 the moment it
passes the cap, the application seeing the client gone. A websocket message
above the cap closes that socket with 1009 (message too big) and the handler
sees a disconnect. Nothing oversized reaches a route, the bridge or the worker.
"""

from __future__ import annotations

import json

MAX_BODY_BYTES = 64 * 1024
WS_MESSAGE_TOO_BIG = 1009


def _too_large_response(max_bytes: int) -> tuple[dict, dict]:
    body = json.dumps({"detail": f"request body larger than {max_bytes} bytes"}).encode()
    start = {"type": "http.response.start", "status": 413,
             "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                         (b"connection", b"close")]}
    return start, {"type": "http.response.body", "body": body}


def _declared_length(scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class BodyLimit:
    """Parameters
    ----------
    app : ASGI application
    max_bytes : int
        The largest HTTP body and websocket message accepted, bytes.
    """

    def __init__(self, app, max_bytes: int = MAX_BODY_BYTES):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http":
            await self._http(scope, receive, send)
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def _http(self, scope, receive, send) -> None:
        declared = _declared_length(scope)
        if declared is not None and declared > self.max_bytes:
            for message in _too_large_response(self.max_bytes):
                await send(message)
            return
        received = 0
        refused = False
        started = False

        async def counting_receive():
            nonlocal received, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    refused = True
                    if not started:
                        for reply in _too_large_response(self.max_bytes):
                            await send(reply)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message):
            nonlocal started
            if refused:
                return                    # the 413 went out already: the application's reply is dropped
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, counting_receive, guarded_send)
        except Exception:
            if not refused:
                raise
            # The application saw the disconnect made up for it (e.g. Starlette's
            # ClientDisconnect while reading the body): the 413 has answered already.

    async def _websocket(self, scope, receive, send) -> None:
        closed = False

        async def limited_receive():
            nonlocal closed
            message = await receive()
            if message["type"] == "websocket.receive":
                text, data = message.get("text"), message.get("bytes")
                size = len(text.encode()) if text is not None else len(data or b"")
                if size > self.max_bytes:
                    closed = True
                    await send({"type": "websocket.close", "code": WS_MESSAGE_TOO_BIG,
                                "reason": f"message larger than {self.max_bytes} bytes"})
                    return {"type": "websocket.disconnect", "code": WS_MESSAGE_TOO_BIG}
            return message

        async def guarded_send(message):
            if not closed:
                await send(message)

        await self.app(scope, limited_receive, guarded_send)
