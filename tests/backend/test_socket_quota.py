"""Sockets per login session are capped: the ninth socket of one session is refused
(1013, with the reason) while another session still connects, and a closed socket
gives its slot back. The app runs under a real uvicorn server, the clients are
``websockets`` connections over TCP (as in ``test_api_websockets``)."""

from __future__ import annotations

import json
import time

import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.api import socket_quota
from backend.core.security import hash_token

LIMIT = socket_quota.MAX_SOCKETS_PER_SESSION


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("socket-quota") / "data", live=True) as api:
        yield api


def _open(api, path: str, who: str):
    return connect(f"{api.server.ws_url}{path}?token={api.tokens[who]}", open_timeout=10, close_timeout=5,
                   ping_interval=None)


def _telemetry(api, who: str):
    """A working telemetry socket of ``who``'s session (its history received), or None when refused."""
    ws = _open(api, "/ws/telemetry", who)
    try:
        ws.send(json.dumps({"signals": ["time"], "rate_hz": 5.0, "history_s": 0.0}))
        if json.loads(ws.recv(timeout=10))["type"] == "history":
            return ws
    except ConnectionClosed:
        pass
    ws.close()
    return None


def _commands(api, who: str):
    """A working ``/ws/commands`` socket of ``who``'s session (a status answered), or None when refused."""
    ws = _open(api, "/ws/commands", who)
    try:
        ws.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "status"}))
        if "result" in json.loads(ws.recv(timeout=20)):
            return ws
    except ConnectionClosed:
        pass
    ws.close()
    return None


def _all_open(api, who: str, count: int) -> bool:
    """Whether ``count`` telemetry sockets of ``who``'s session all work (closed again after)."""
    sockets = [_telemetry(api, who) for _ in range(count)]
    for ws in sockets:
        if ws is not None:
            ws.close()
    return all(sockets)


def _closed_with(ws, timeout: float = 5.0) -> tuple[int, str]:
    """Read until the server closes: its close code and reason."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ws.recv(timeout=max(0.1, deadline - time.monotonic()))
    except ConnectionClosed as exc:
        return (exc.rcvd.code, exc.rcvd.reason) if exc.rcvd is not None else (1006, "")
    except TimeoutError:
        pass
    raise AssertionError(f"the server did not close the socket within {timeout} s")


def test_the_ninth_socket_of_a_session_is_refused_while_another_session_connects(api):
    opened = []
    try:
        for k in range(LIMIT):                       # the session's eight: commands and telemetry together
            ws = _commands(api, "viewer1") if k < 2 else _telemetry(api, "viewer1")
            assert ws is not None, f"socket {k + 1} of {LIMIT} was refused"
            opened.append(ws)
        for path in ("/ws/telemetry", "/ws/commands"):       # one more of either kind, closed unasked
            with _open(api, path, "viewer1") as ws:
                code, reason = _closed_with(ws)
            assert code == 1013 and "too many sockets" in reason, (path, code, reason)
        # another session is not held back by this one's sockets
        other, commands = _telemetry(api, "operator1"), _commands(api, "operator1")
        assert other is not None and commands is not None
        hub = api.app.state.telemetry
        mine = [s for s in list(hub.subscribers) if s.session == hash_token(api.tokens["operator1"])]
        assert [s.role for s in mine] == ["operator"]              # its share comes before viewers'
        other.close()
        commands.close()
        # a socket that closes gives its slot back (once its handler has ended)
        opened.pop().close()
        opened.append(wait_until(lambda: _telemetry(api, "viewer1"), 10.0, 0.2, "the slot to be given back"))
    finally:
        for ws in opened:
            ws.close()
    wait_until(lambda: _all_open(api, "viewer1", LIMIT), 10.0, 0.5, "every slot to be given back")


def test_a_quota_gives_each_key_its_limit():
    quota = socket_quota.SocketQuota(limit=2)
    assert quota.acquire("a") and quota.acquire("a") and not quota.acquire("a")
    assert quota.acquire("b")                        # another session has its own
    quota.release("a")
    assert quota.acquire("a") and not quota.acquire("a")
    for _ in range(3):                               # more releases than slots held: none owed
        quota.release("a")
    assert quota.acquire("a") and quota.acquire("a") and not quota.acquire("a")
