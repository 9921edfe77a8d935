"""``lbcb-om serve`` against clients that hold connections open, and what its log keeps.

One server (a subprocess, :class:`servers.RemoteServer`) on loopback, with raw
sockets as the clients: half-sent headers are closed after the header timeout,
however slowly the bytes keep coming; one address gets at most
:data:`~backend.api.connection_limits.MAX_CONNECTIONS_PER_ADDRESS` connections,
websockets included, and its slots come back as they close. Loopback is the
one address a test has, so the cap is seen applying to it and no other address
is tried. The log it writes holds no invitation token, session token or traceback.
"""

from __future__ import annotations

import math
import socket
import time

import httpx
import pytest
from servers import RemoteServer
from websockets.sync.client import connect

from backend.api.connection_limits import HEADER_TIMEOUT_S, MAX_CONNECTIONS_PER_ADDRESS
from backend.api.socket_quota import MAX_SOCKETS_PER_SESSION

PARTIAL = b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n"      # no blank line: the headers never end
SLACK_S = 5.0                                                     # a loaded 2-core machine's delay


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    backend = RemoteServer(data_dir=tmp_path_factory.mktemp("limits") / "data")
    try:
        backend.start()
        yield backend
    finally:
        backend.stop()


def _socket(server) -> socket.socket:
    connection = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    connection.setblocking(False)
    return connection


def _closed(connection: socket.socket) -> bool:
    """Whether the server has closed ``connection`` (what it sent before is read and dropped)."""
    try:
        while connection.recv(65536):
            pass
        return True                      # end of stream
    except BlockingIOError:
        return False
    except ConnectionError:
        return True


def _response(connection: socket.socket, timeout_s: float = 10.0) -> bytes:
    """All the server sends until it closes ``connection`` (or ``timeout_s`` passes)."""
    connection.settimeout(timeout_s)
    received = b""
    try:
        while data := connection.recv(65536):
            received += data
    except (ConnectionError, TimeoutError):
        pass
    return received


def test_headers_not_complete_in_time_are_closed_however_slowly_they_trickle(server):
    opened = time.monotonic()
    trickling = [_socket(server) for _ in range(MAX_CONNECTIONS_PER_ADDRESS // 2)]
    for connection in trickling:
        connection.sendall(PARTIAL)
    kept_alive = _socket(server)                          # one full request first, then half a second one
    kept_alive.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    kept_alive.settimeout(10)
    assert kept_alive.recv(65536).startswith(b"HTTP/1.1 200")
    answered = time.monotonic()
    kept_alive.setblocking(False)
    kept_alive.sendall(PARTIAL)
    closed_after: dict[int, float] = {}
    pending = [*trickling, kept_alive]
    while pending and time.monotonic() - opened < HEADER_TIMEOUT_S + SLACK_S:
        for connection in list(pending):
            if _closed(connection):
                start = answered if connection is kept_alive else opened
                closed_after[connection.fileno()] = time.monotonic() - start
                pending.remove(connection)
            else:
                try:
                    connection.sendall(b"X-Slow: 1\r\n")   # a header line a second: still not complete
                except ConnectionError:
                    pass
        time.sleep(1.0)
    still_open = len(pending)
    for connection in [*trickling, kept_alive]:
        connection.close()
    assert still_open == 0, f"{still_open} connections with half-sent headers still open " \
                            f"{HEADER_TIMEOUT_S + SLACK_S} s after they opened"
    assert min(closed_after.values()) >= HEADER_TIMEOUT_S - 1.0, closed_after     # the timeout, not sooner
    _no_traceback(server.log_tail(200))


def _no_traceback(log: str) -> None:
    """The server logged no traceback; if it did, the failure shows it whole."""
    if "Traceback" in log:
        start = log.rfind("\n", 0, max(0, log.index("Traceback") - 200))
        raise AssertionError("the server logged a traceback:\n" + log[start + 1:][:6000])


def test_one_address_gets_at_most_the_cap_and_its_slots_come_back(server):
    # Websockets hold their slot as long as they are open (partial headers would be closed
    # by the header timeout partway through the test); a login session keeps at most
    # MAX_SOCKETS_PER_SESSION open, so the sockets come from several.
    tokens = [server.login().json()["token"]
              for _ in range(math.ceil(MAX_CONNECTIONS_PER_ADDRESS / MAX_SOCKETS_PER_SESSION))]
    sockets = [connect(f"ws://127.0.0.1:{server.port}/ws/commands?token={tokens[k // MAX_SOCKETS_PER_SESSION]}",
                       open_timeout=10, ping_interval=None) for k in range(MAX_CONNECTIONS_PER_ADDRESS)]
    try:
        refused_at = time.monotonic()
        over = socket.create_connection(("127.0.0.1", server.port), timeout=10)
        reply = _response(over)
        refused_s = time.monotonic() - refused_at
        over.close()
        assert reply.startswith(b"HTTP/1.1 503") and b"too many connections" in reply, reply
        assert refused_s < 5.0, refused_s                   # at once, not after a timeout
        sockets.pop().close()                              # one slot free: one request gets through
        assert httpx.get(f"{server.base}/api/health", timeout=10).status_code == 200
    finally:
        for ws in sockets:
            ws.close()
    with httpx.Client(base_url=server.base, timeout=10) as http:   # all of them back
        assert all(http.get("/api/health").status_code == 200 for _ in range(3))
    parallel = [_socket(server) for _ in range(MAX_CONNECTIONS_PER_ADDRESS)]
    try:
        for connection in parallel:
            connection.sendall(b"GET /api/health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        assert all(_response(connection).startswith(b"HTTP/1.1 200") for connection in parallel)
    finally:
        for connection in parallel:
            connection.close()
    log = server.log_tail(400)
    assert "connections from 127.0.0.1 refused" in log
    _no_traceback(log)


def test_the_log_keeps_no_invitation_or_session_token(server):
    with server.client() as admin:
        created = admin.post("/api/invitations", json={"label": "log check", "hours": 1}).json()
        session_token = admin.headers["Authorization"].removeprefix("Bearer ")
    invitation = created["token"]
    page = httpx.get(f"{server.base}/invite/{invitation}", timeout=10)
    assert page.status_code == 200 and "Watch" in page.text
    with connect(f"ws://127.0.0.1:{server.port}/ws/commands?token={session_token}", open_timeout=10,
                 ping_interval=None):
        pass
    log = server.log_path.read_text(errors="replace")
    assert '"GET /invite/[redacted] HTTP/1.1" 200' in log
    assert "/ws/commands?token=[redacted]" in log
    assert invitation not in log and session_token not in log
