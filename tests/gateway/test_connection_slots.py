"""Connections that never open a session free their slot within the open timeout
(report §5.4.3's access rules): eight idle sockets from an allowed address must
not keep a coordinator out for the idle timeout (300 s), on either protocol."""

from __future__ import annotations

import socket
import time

import pytest
from binary_client import BinaryClient, wait_until
from fakes import FakeRemoteBox, LineClient, RunningTextServer

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping

#: Short enough for a test, longer than a loaded machine takes between a connect and its first message.
OPEN_TIMEOUT_S = 1.5
#: How long a coordinator may take to get in past the idle sockets: the open timeout and a loaded
#: machine's delays (far under the 300 s idle timeout the slots were held for).
GET_IN_BOUND_S = OPEN_TIMEOUT_S + 20.0


def _idle_sockets(port: int, count: int) -> list[socket.socket]:
    return [socket.create_connection(("127.0.0.1", port), timeout=10.0) for _ in range(count)]


def _text_open(port: int) -> LineClient | None:
    """A connection whose open-session was accepted, or None (refused: the slots are full)."""
    client = LineClient(socket.create_connection(("127.0.0.1", port), timeout=10.0))
    try:
        reply = client.ask("open-session\tcoordinator")
    except (AssertionError, OSError):
        client.close()
        return None
    if reply[0] != "OK":
        client.close()
        return None
    return client


def test_eight_idle_text_sockets_do_not_keep_a_coordinator_out():
    box = FakeRemoteBox()
    policy = AccessPolicy(open_timeout_s=OPEN_TIMEOUT_S)
    with RunningTextServer(box, policy) as gateway:
        idle = _idle_sockets(gateway.port, policy.max_connections)
        assert wait_until(lambda: len(gateway.server.sessions()) == policy.max_connections, 10.0)
        start = time.monotonic()
        coordinator = None
        while coordinator is None and time.monotonic() - start < GET_IN_BOUND_S:
            coordinator = _text_open(gateway.port)
            if coordinator is None:
                time.sleep(0.1)
        assert coordinator is not None, f"no session within {GET_IN_BOUND_S} s"
        for sock in idle:                                     # each told why, then closed
            reply = LineClient(sock).read_line()
            assert reply.startswith("NOK\t0\t-\tno session opened within 1.5 s")
            sock.close()
        assert coordinator.ask("propose\tt1\tMDL-00-01\tx\tdisplacement\t1.0e-3")[0] == "OK"
        assert coordinator.ask("execute\tt1")[-1] == "Done"
        coordinator.close()
    assert box.holds == ["remote client disconnected"]


def test_an_open_session_is_not_closed_by_the_open_timeout():
    box = FakeRemoteBox()
    with RunningTextServer(box, AccessPolicy(open_timeout_s=OPEN_TIMEOUT_S)) as gateway:
        client = gateway.connect()
        assert client.ask("open-session\ts1")[0] == "OK"
        time.sleep(2 * OPEN_TIMEOUT_S)
        assert client.ask("get-control-point\tcp\tMDL-00-01")[0] == "OK"
        client.close()


def test_lines_without_an_open_session_do_not_keep_the_slot():
    with RunningTextServer(FakeRemoteBox(), AccessPolicy(open_timeout_s=1.0)) as gateway:
        client = gateway.connect()
        start = time.monotonic()
        closed = False
        while time.monotonic() - start < 20.0 and not closed:
            try:
                reply = client.ask("get-parameter\tg\tMDL-00-01\tn")
            except (AssertionError, OSError):
                closed = True
                break
            if "no session opened" in reply[-1]:
                closed = client.read_line() is None
            time.sleep(0.2)
        assert closed


def test_eight_binary_sockets_without_a_header_do_not_keep_a_coordinator_out():
    box = FakeRemoteBox()
    policy = AccessPolicy(open_timeout_s=OPEN_TIMEOUT_S)
    server = BinaryServer(box, default_mapping(), port=0, policy=policy)
    server.start()
    try:
        idle = _idle_sockets(server.port, policy.max_connections)
        assert wait_until(lambda: server.accepted == policy.max_connections, 10.0)
        start = time.monotonic()
        force = None
        while force is None and time.monotonic() - start < GET_IN_BOUND_S:
            client = BinaryClient(server.port)
            try:
                client.send(3, 0.0, 1e-3)
                force = client.ask(10)
            except OSError:
                client.close()
                time.sleep(0.1)
        assert force is not None, f"no session within {GET_IN_BOUND_S} s"
        assert force[1] == pytest.approx(1e3)
        for sock in idle:
            sock.settimeout(10.0)
            assert sock.recv(1) == b""                        # closed by the gateway
            sock.close()
        client.send(99)
        assert client.closed_by_server()
    finally:
        server.stop()


@pytest.mark.parametrize("value", ["0", "-1"])
def test_the_gateway_process_refuses_an_open_timeout_that_is_not_positive(value, monkeypatch, capsys):
    from backend.gateway import process
    monkeypatch.setenv(process.TOKEN_VARIABLE, "t0ken")
    assert process.main(["--backend-link", "/nonexistent/link.sock", "--open-timeout-s", value]) == 2
    assert "timeouts must be positive" in capsys.readouterr().err
