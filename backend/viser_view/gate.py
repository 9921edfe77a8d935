"""viser's loopback port, open to the backend's relays only: one ticket per relay, no client page.

viser's websocket server is the ``websockets`` library's asyncio server, opened
inside ``viser.ViserServer()`` with a ``process_request`` hook of viser's own
that serves viser's client page to any request and lets any websocket in. While
the server opens, :func:`guarding` makes that call use :meth:`Gate.check`
instead, so every connection to the port, from the first, is checked:

- a request that is not a websocket upgrade is answered 404: the client page is
  served by the backend (``/viser/``, behind the login), not here;
- a request with an ``Origin`` header (a browser page) is refused, 403;
- a websocket without a ticket the gate issued, in ``Authorization: Bearer``,
  is refused, 403. A ticket is 256 random bits, issued by :meth:`Gate.issue` to
  one relay of the backend and good for one connection; at most ``capacity``
  are out at once, which caps the number of 3D viewers.

The ticket also tells the view which relay a viser client is
(:meth:`Gate.ticket_in`), so the relay can pass on only that client's own
control changes.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import secrets
import threading
from collections.abc import Iterator

import websockets.asyncio.server

_SERVE_PATCH = threading.Lock()        # one viser server opens at a time through the guarded call


class Gate:
    """The tickets out and the check of each connection to viser's port.

    Parameters
    ----------
    capacity : int
        The most tickets out at once (relays connected or connecting).
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError("the 3D view needs room for at least one viewer")
        self.capacity = capacity
        self._lock = threading.Lock()
        self._issued: dict[str, bool] = {}          # ticket -> used by a connection already

    def issue(self) -> str | None:
        """A new ticket, or None when ``capacity`` are out."""
        with self._lock:
            if len(self._issued) >= self.capacity:
                return None
            ticket = secrets.token_urlsafe(32)
            self._issued[ticket] = False
            return ticket

    def withdraw(self, ticket: str) -> None:
        """The relay holding ``ticket`` has ended: its place is free."""
        with self._lock:
            self._issued.pop(ticket, None)

    def outstanding(self) -> int:
        """How many tickets are out."""
        with self._lock:
            return len(self._issued)

    @staticmethod
    def headers(ticket: str) -> dict[str, str]:
        """The handshake headers a relay connects to viser with."""
        return {"Authorization": f"Bearer {ticket}"}

    def ticket_in(self, headers) -> str | None:
        """The issued ticket in a handshake's ``headers``, or None."""
        given = headers.get("Authorization", "")
        if not given.startswith("Bearer "):
            return None
        given = given[len("Bearer "):].encode()
        with self._lock:
            return next((t for t in self._issued if hmac.compare_digest(t.encode(), given)), None)

    def check(self, connection, request):
        """The ``process_request`` hook: None lets a ticket's first websocket in; anything
        else gets an HTTP refusal."""
        if request.headers.get("Upgrade", "").lower() != "websocket":
            return connection.respond(http.HTTPStatus.NOT_FOUND, "the 3D view is served by the backend, at /viser/\n")
        if "Origin" in request.headers:
            return connection.respond(http.HTTPStatus.FORBIDDEN, "browsers reach the 3D view through the backend\n")
        ticket = self.ticket_in(request.headers)
        with self._lock:
            fresh = ticket is not None and self._issued.get(ticket) is False
            if fresh:
                self._issued[ticket] = True
        if not fresh:
            return connection.respond(http.HTTPStatus.FORBIDDEN, "no ticket for the 3D view\n")
        return None


@contextlib.contextmanager
def guarding(gate: Gate) -> Iterator[None]:
    """Within: a websockets asyncio server opened (viser's) checks connections with ``gate``.

    viser opens its server from its own thread before ``ViserServer()`` returns,
    looking ``websockets.asyncio.server.serve`` up at that moment (and again for
    each busy port it skips), so the replacement is in place for exactly that.
    """
    original = websockets.asyncio.server.serve

    def serve(handler, *args, process_request=None, **kwargs):    # noqa: ARG001 - viser's hook is replaced
        return original(handler, *args, process_request=gate.check, **kwargs)

    with _SERVE_PATCH:
        websockets.asyncio.server.serve = serve
        try:
            yield
        finally:
            websockets.asyncio.server.serve = original
