"""Connections no client can hold open for nothing: a header timeout and a per-address cap.

uvicorn's HTTP protocol waits for a request's headers without a deadline: a
client that opens a connection and sends half a request line keeps it, and a
thousand such clients keep a thousand (a file descriptor and a protocol object
each). ``lbcb-om serve`` therefore serves with :class:`LimitedHttpToolsProtocol`,
uvicorn's httptools protocol with two limits added:

- **Header timeout.** A request's headers must be complete within
  :data:`HEADER_TIMEOUT_S` of the connection opening (after the TLS handshake,
  with TLS in the server) or of the previous response on a keep-alive
  connection; otherwise the connection is closed. Bytes trickling in do not
  extend it. A request's body and an open websocket are not timed here.
- **Per-address cap.** At most :data:`MAX_CONNECTIONS_PER_ADDRESS` connections
  from one client address are open at once, websockets counted until they
  close. One more is answered 503 and closed at once. A trusted proxy's
  address (``--trusted-proxy``) is exempt: every remote viewer arrives through
  it, and the proxy limits its own clients.

The counts are per process (``serve`` runs one server).
"""

from __future__ import annotations

import asyncio
import functools
import ipaddress
import logging
from collections import Counter

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

HEADER_TIMEOUT_S = 10.0
"""A browser sends its headers in one packet; 10 s leaves room for a few lost ones on a bad link."""
MAX_CONNECTIONS_PER_ADDRESS = 64
"""A lab PC's browser: its 6 HTTP connections to the host, and 3-4 websockets per dashboard tab for a dozen tabs."""

_REFUSAL_TEXT = b"too many connections from this address\n"
_REFUSAL = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: text/plain; charset=utf-8\r\n"
            b"content-length: %d\r\nconnection: close\r\n\r\n%s" % (len(_REFUSAL_TEXT), _REFUSAL_TEXT))

log = logging.getLogger(__name__)
_open: Counter[str] = Counter()     # client address -> connections counted against the cap
_refusing: set[str] = set()          # addresses at the cap whose refusals were logged already


def _release(address: str | None) -> None:
    if address is None:
        return
    remaining = _open[address] - 1
    if remaining > 0:
        _open[address] = remaining
    else:
        del _open[address]
    if remaining < MAX_CONNECTIONS_PER_ADDRESS:
        _refusing.discard(address)


@functools.lru_cache(maxsize=8)
def _networks(allowed: tuple[str, ...]) -> tuple:
    networks = []
    for entry in allowed:
        try:
            networks.append(ipaddress.ip_network(entry.strip(), strict=False))
        except ValueError:
            pass                      # "*" or a name: no address of its own to exempt
    return tuple(networks)


def _exempt(config, host: str) -> bool:
    """Whether ``host`` is a proxy the server believes (``--trusted-proxy``)."""
    if not config.proxy_headers:
        return False
    allowed = config.forwarded_allow_ips
    allowed = tuple(allowed.split(",") if isinstance(allowed, str) else allowed)
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        return False
    return any(address in network for network in _networks(allowed))


@functools.cache
def _releasing(ws_class: type) -> type:
    """``ws_class`` releasing the address it was counted under when its connection ends."""

    class Releasing(ws_class):
        counted_address: str | None = None

        def connection_lost(self, exc: Exception | None) -> None:
            try:
                super().connection_lost(exc)
            finally:
                _release(self.counted_address)
                self.counted_address = None

    Releasing.__name__ = Releasing.__qualname__ = f"Releasing{ws_class.__name__}"
    return Releasing


class LimitedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with the header timeout and the per-address cap.

    A websocket upgrade hands the connection (and its count) to uvicorn's
    websocket protocol, subclassed to release the count when it closes.
    """

    def __init__(self, config, server_state, app_state, _loop=None) -> None:
        super().__init__(config, server_state, app_state, _loop)
        if self.ws_protocol_class is not None:
            self.ws_protocol_class = _releasing(self.ws_protocol_class)
        self.counted_address: str | None = None
        self.header_timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        host = self.client[0] if self.client else None
        if host is not None and not _exempt(self.config, host):
            if _open[host] >= MAX_CONNECTIONS_PER_ADDRESS:
                if host not in _refusing:
                    _refusing.add(host)
                    log.warning("connections from %s refused: %d open already, the most one address may have",
                                host, _open[host])
                transport.write(_REFUSAL)
                transport.close()
                return
            _open[host] += 1
            self.counted_address = host
        self._start_header_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._stop_header_timer()
        try:
            super().connection_lost(exc)
        finally:
            _release(self.counted_address)
            self.counted_address = None

    def on_headers_complete(self) -> None:
        self._stop_header_timer()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # uvicorn arms its keep-alive timer when the connection waits for the next request
        # (none pipelined, not closing): the next request's headers are due from now. Any
        # byte cancels that timer; this one only complete headers do.
        if self.timeout_keep_alive_task is not None:
            self._start_header_timer()

    def handle_websocket_upgrade(self) -> None:
        super().handle_websocket_upgrade()
        self.transport.get_protocol().counted_address = self.counted_address
        self.counted_address = None

    def _start_header_timer(self) -> None:
        self._stop_header_timer()
        self.header_timer = self.loop.call_later(HEADER_TIMEOUT_S, self._headers_too_slow)

    def _stop_header_timer(self) -> None:
        if self.header_timer is not None:
            self.header_timer.cancel()
            self.header_timer = None

    def _headers_too_slow(self) -> None:
        self.header_timer = None
        if not self.transport.is_closing():
            self.transport.close()
