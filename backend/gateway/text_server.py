"""The text protocol's TCP server (DESIGN §7A), on asyncio.

One ``TextSession`` per connection. The box is called on a worker thread, so a
step that takes seconds blocks neither other connections nor the detection of a
client that goes away: a client that disconnects mid-step leaves the box holding
(``hold``) and its session released. A line longer than the policy's maximum is
answered NOK and the connection closed; no line within the idle timeout holds the
box and ends the session; a client that stops reading is dropped once a reply
has waited ``write_timeout_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time

from backend.gateway.access import AccessPolicy
from backend.gateway.text_protocol import TextSession, nok

log = logging.getLogger(__name__)

SEND_BUFFER_BYTES = 64 * 1024


class TextServer:
    """Serves the text protocol on ``host:port`` in front of ``box``.

    Parameters
    ----------
    box : RemoteBox
        Shared by every connection (wrap it in ``access.SingleController``).
    policy : AccessPolicy
        Allow-list, API key, sizes and timeouts.
    host : str
        Address to listen on (loopback by default).
    port : int
        TCP port; 0 picks a free one (``port`` holds it after ``start``).
    """

    def __init__(self, box, policy: AccessPolicy, host: str = "127.0.0.1", port: int = 6347):
        self.box, self.policy, self.host, self.port = box, policy, host, port
        self._server: asyncio.AbstractServer | None = None
        self._connections: dict[int, tuple[TextSession, float]] = {}
        self._handlers: set[asyncio.Task] = set()
        self._writers: set[asyncio.StreamWriter] = set()

    async def start(self) -> int:
        """Listen; the bound port."""
        self._server = await asyncio.start_server(self._serve, self.host, self.port,
                                                  limit=self.policy.max_message_bytes)
        self.port = self._server.sockets[0].getsockname()[1]
        return self.port

    async def close(self) -> None:
        """Stop listening and drop every connection (their sessions end: the box holds)."""
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        for writer in list(self._writers):
            writer.transport.abort()
        await asyncio.gather(*self._handlers, return_exceptions=True)

    def sessions(self) -> list[dict]:
        """The open connections: client address, session id (None before open-session), age (s)."""
        now = time.monotonic()
        return [{"protocol": "text", "client": session.client, "session": session.session,
                 "connected_s": round(now - since, 1)}
                for session, since in list(self._connections.values())]

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername") or ("?", 0)
        client = f"{peer[0]}:{peer[1]}"
        handler = asyncio.current_task()
        self._handlers.add(handler)
        self._writers.add(writer)
        # A small kernel send buffer: a client that stops reading backs the replies
        # up after ~64 KiB, so the write timeout finds it instead of megabytes queueing.
        sock = writer.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
        try:
            if not self.policy.client_allowed(str(peer[0])):
                log.warning("text gateway: %s refused (not in the allow-list)", client)
                await self._reply(writer, nok("-", "client address not allowed"))
            elif len(self._connections) >= self.policy.max_connections:
                await self._reply(writer, nok("-", f"at most {self.policy.max_connections} connections"))
            else:
                await self._converse(TextSession(self.box, client, self.policy), reader, writer)
        except (ConnectionError, asyncio.TimeoutError) as exc:
            log.info("text gateway: %s dropped (%s)", client, type(exc).__name__)
        finally:
            writer.transport.abort()            # unsent replies are dropped, not waited for
            self._writers.discard(writer)
            self._handlers.discard(handler)

    async def _converse(self, session: TextSession, reader, writer) -> None:
        key = id(session)
        self._connections[key] = (session, time.monotonic())
        reading: asyncio.Future | None = None
        try:
            while not session.closed:
                if reading is None:
                    reading = asyncio.ensure_future(reader.readuntil(b"\n"))
                try:
                    line = await asyncio.wait_for(asyncio.shield(reading), self.policy.idle_timeout_s)
                except asyncio.TimeoutError:
                    await asyncio.to_thread(session.end, "idle timeout")
                    await self._reply(writer, nok("-", "idle timeout: the box holds, session closed"))
                    return
                except asyncio.LimitOverrunError:
                    await self._reply(writer, nok("-", f"message longer than {self.policy.max_message_bytes} "
                                                       "bytes; connection closed"))
                    return
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                reading = None
                text = line.decode("ascii", errors="replace")
                handling = asyncio.ensure_future(asyncio.to_thread(session.handle, text))
                reading = asyncio.ensure_future(reader.readuntil(b"\n"))
                await asyncio.wait({handling, reading}, return_when=asyncio.FIRST_COMPLETED)
                if not handling.done() and reading.done() and reading.exception() is not None:
                    # The client went away while the box was moving: it holds where it is.
                    await asyncio.to_thread(self.box.hold, "remote client disconnected mid-step")
                reply = await handling
                if reading.done() and reading.exception() is not None:
                    return
                await self._reply(writer, reply)
        finally:
            if reading is not None and not reading.done():
                reading.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                if reading is not None:
                    await asyncio.gather(reading, return_exceptions=True)
            self._connections.pop(key, None)
            await asyncio.to_thread(session.end, "remote client disconnected")

    async def _reply(self, writer: asyncio.StreamWriter, line: str) -> None:
        writer.write(line.encode("ascii", errors="replace") + b"\r\n")
        await asyncio.wait_for(writer.drain(), self.policy.write_timeout_s)
