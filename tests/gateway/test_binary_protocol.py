"""The binary protocol (DESIGN §7B, §10) against a linear-spring box: sessions in
genericClient's exact sequences, the mapping, refusals, timeouts, disconnects."""

from __future__ import annotations

import socket
import struct
import threading

import numpy as np
import pytest
from binary_client import GENERIC_CLIENT_HEADER, BinaryClient, wait_until
from fakes import DEFAULT_STIFFNESS, FakeRemoteBox

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_protocol import MAX_DATA_SIZE, SessionAborted, parse_header
from backend.gateway.binary_server import BinaryServer, _tune
from backend.gateway.mapping import default_mapping, mapping_from_dict

K_X = DEFAULT_STIFFNESS[0, 0]


@pytest.fixture
def box():
    return FakeRemoteBox()


def _serve(box, mapping=None, **policy):
    server = BinaryServer(box, mapping or default_mapping(), port=0, policy=AccessPolicy(**policy))
    server.start()
    return server


@pytest.fixture
def server(box):
    server = _serve(box)
    yield server
    server.stop()


def _ended(server) -> bool:
    return wait_until(lambda: not server.sessions())


def test_a_generic_client_step_moves_the_box_once_and_answers_force_and_stiffness(box, server):
    client = BinaryClient(server.port)
    client.send(3, 0.0, 0.002, 0, 0, 0, 0, 0.01)                   # d, v, a, t = 0.01 s
    k = client.ask(13)[:4].reshape(2, 2, order="F")
    np.testing.assert_allclose(k, K_X * np.array([[1, -1], [-1, 1]]))
    assert not client.ask(14)[:4].any()
    force = client.ask(10)
    np.testing.assert_allclose(force[:2], [-K_X * 0.002, K_X * 0.002])
    assert not force[2:].any()
    client.ask(14), client.ask(13)
    client.send(3, 0.0, 0.002, 0, 0, 0, 0, 0.02)                   # same trial, the step's end time
    client.send(5)
    assert client.ask(11)[0] == 0.02
    client.send(99)
    assert client.closed_by_server()
    assert _ended(server)
    assert box.steps == [([0.002, 0, 0, 0, 0, 0], ["displacement"] * 6)]
    assert box.holds == [] and box.session is None


def test_a_commit_executes_a_trial_nothing_has_asked_for_yet(box, server):
    client = BinaryClient(server.port)
    client.send(3, 0.0, -0.001)
    client.ask(13)
    assert box.steps == []
    client.send(5)
    assert client.ask(7)[1] == pytest.approx(-0.0005)            # least squares: d = T⁺·x
    assert [target[0] for target, _ in box.steps] == [-0.001]
    client.close()


def test_the_element_zero_is_the_pose_when_the_session_opened(box):
    box.open("local", "setup")
    box.step([0.001, 0.0005, 0, 0, 0, 0], ["displacement"] * 6)
    box.close()
    server = _serve(box)
    try:
        client = BinaryClient(server.port)
        assert client.ask(7)[:2].tolist() == [0.0, 0.0]
        client.send(3, 0.0, 0.002)
        client.ask(10)
        assert box.steps[-1][0][:2] == pytest.approx([0.003, 0.0005])
        client.close()
    finally:
        server.stop()


def test_scale_factors_and_a_held_axial_load(box):
    mapping = mapping_from_dict({"element_dofs": 2, "transform": {"x": [-1, 1]}, "displacement_scale": 0.2,
                                 "force_scale": 25.0, "held_loads": {"z": 3000.0}})
    server = _serve(box, mapping)
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.01)
        force = client.ask(10)[:2]
        target, modes = box.steps[-1]
        assert target[0] == pytest.approx(0.002) and target[2] == 3000.0
        assert modes == ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
        np.testing.assert_allclose(force, 25.0 * K_X * 0.002 * np.array([-1, 1]))      # s_f·Tᵀ·F
        k = client.ask(13)[:4].reshape(2, 2, order="F")
        np.testing.assert_allclose(k, 25.0 * 0.2 * K_X * np.array([[1, -1], [-1, 1]]))  # s_f·s_d·Tᵀ·K·T
        np.testing.assert_allclose(k @ [0.0, 0.01], force)          # the stiffness told is the force answered
        client.close()
    finally:
        server.stop()


def test_openfresco_generic_tcp_sequence_gets_its_daq_response(box, server):
    client = BinaryClient(server.port, header=(2, 0, 0, 0, 0, 2, 0, 0, 2, 0, 256))
    client.send(3, 0.0, 0.001)
    daq = client.ask(6)
    np.testing.assert_allclose(daq[:4], [-0.0005, 0.0005, -K_X * 0.001, K_X * 0.001])
    client.send(99)
    assert client.closed_by_server() and _ended(server)
    assert len(box.steps) == 1


def test_a_step_the_box_refuses_ends_the_session_and_holds(box, server):
    client = BinaryClient(server.port)
    client.send(3, 0.0, 0.5)                                     # 500 mm: outside the bands
    reply = client.ask(10)                                       # answered: NaN, not a hang
    assert np.all(np.isnan(reply)) and box.session is None      # control released at once
    assert client.refused() and _ended(server)
    assert box.steps == [] and box.holds == ["binary session closed: step refused: "
                                             "target outside the Cartesian displacement limits"]


def test_the_local_estop_wins(box, server):
    client = BinaryClient(server.port)
    client.send(3, 0.0, 0.001)
    box.estop()
    assert client.refused() and box.steps == []


def test_a_client_that_disconnects_mid_step_leaves_the_box_holding(box):
    started, release = threading.Event(), threading.Event()
    step = box.step

    def slow_step(target, modes):
        started.set()
        release.wait(5.0)
        return step(target, modes)

    box.step = slow_step
    server = _serve(box)
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.001)
        client.send(10)
        assert started.wait(5.0)
        client.close()
        assert wait_until(lambda: box.holds == ["binary client disconnected mid-step"])    # while it runs
        release.set()
        assert _ended(server)
        assert box.holds == ["binary client disconnected mid-step"] and box.session is None
    finally:
        server.stop()


def test_an_idle_client_is_closed_and_the_box_holds(box):
    server = _serve(box, idle_timeout_s=1.0)      # > a loaded machine's delay before the first send
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.001)
        assert client.closed_by_server()
        assert _ended(server)
        assert box.holds == ["binary client timed out"] and box.steps == []
    finally:
        server.stop()


def test_a_client_that_stops_reading_is_dropped(box):
    server = _serve(box, write_timeout_s=0.3, idle_timeout_s=30.0)
    try:
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect(("127.0.0.1", server.port))
        sock.sendall(struct.pack("<11i", *GENERIC_CLIENT_HEADER))
        request = np.zeros(256)
        request[0] = 10
        sock.settimeout(10.0)

        def flood():
            try:
                for _ in range(20000):
                    sock.sendall(request.tobytes())
            except OSError:
                pass

        flooder = threading.Thread(target=flood, daemon=True)
        flooder.start()
        assert wait_until(lambda: box.holds == ["binary client timed out"], 10.0)
        assert _ended(server)
        sock.close()
        flooder.join(5.0)
    finally:
        server.stop()


def test_one_remote_controller_at_a_time(box, server):
    first = BinaryClient(server.port)
    first.ask(10)
    second = BinaryClient(server.port)
    assert second.refused()
    first.send(3, 0.0, 0.001)
    assert first.ask(10)[1] == pytest.approx(K_X * 0.001)
    assert box.holds == []
    first.close()


def test_remote_control_off_refuses_the_session(server):
    server.box.remote_enabled = False
    client = BinaryClient(server.port)
    assert client.refused() and _ended(server)
    assert server.box.steps == [] and server.box.holds == []


def test_clients_off_the_allow_list_are_closed_on_arrival(box):
    server = _serve(box, allowed_clients=("10.0.0.0/8",))
    try:
        client = BinaryClient(server.port)
        assert client.closed_by_server()
        assert box.session is None
    finally:
        server.stop()


def test_messages_above_the_maximum_size_are_refused(box):
    server = _serve(box, max_message_bytes=1024)
    try:
        client = BinaryClient(server.port)                      # 256 float64 = 2048 bytes
        assert client.closed_by_server() and box.session is None
    finally:
        server.stop()


@pytest.mark.parametrize("header, reason", [
    ((3, 3, 3, 0, 1, 0, 0, 0, 3, 0, 256), "3 trial displacements"),
    ((2, 2, 2, 2, 1, 0, 0, 0, 2, 0, 256), "force commands"),
    ((2, 2, 2, 0, 1, 0, 0, 0, 2, 0, MAX_DATA_SIZE + 1), "dataSize"),
    ((2, 2, 2, 0, 1, 0, 0, 0, 2, 0, 4), "cannot hold"),
    ((2, 2, 2, 0, 2, 0, 0, 0, 2, 0, 256), "ctrl_time"),
    ((2, -1, 2, 0, 1, 0, 0, 0, 2, 0, 256), "ctrl_vel"),
])
def test_size_headers_the_gateway_does_not_serve_say_why(header, reason):
    with pytest.raises(SessionAborted, match=reason):
        parse_header(struct.pack("<11i", *header), 2)


def test_server_sockets_have_nodelay_and_quickack():
    with socket.create_server(("127.0.0.1", 0)) as listener:
        client = socket.create_connection(listener.getsockname())
        conn, _ = listener.accept()
        with client, conn:
            _tune(conn)
            assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) == 1
            assert conn.getsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK) == 1


def test_out_of_order_actions_move_nothing_and_answer_from_where_the_box_is(box, server):
    client = BinaryClient(server.port)
    client.send(5)
    client.send(4)
    assert client.ask(10)[:2].tolist() == [0.0, 0.0]
    assert client.ask(7)[:2].tolist() == [0.0, 0.0]
    assert client.ask(15)[:4].tolist() == [0.0] * 4
    client.send(3, 0.0, 0.0)                                     # the pose it is at
    client.send(4)
    assert box.steps == []
    client.close()
    assert _ended(server)


def test_a_session_after_a_bad_one_works(box, server):
    bad = BinaryClient(server.port)
    bad.send(float("nan"))
    assert bad.refused() and _ended(server)
    good = BinaryClient(server.port)
    good.send(3, 0.0, 0.001)
    assert good.ask(10)[1] == pytest.approx(K_X * 0.001)
    good.close()


def test_the_tangent_stiffness_is_the_jacobian_after_the_last_step_read_once_a_step(box):
    server = _serve(box, mapping_from_dict({"element_dofs": 2, "transform": {"x": [-1, 1]}, "force": "measured"}))
    try:
        reads = []
        stiffness = box.stiffness
        box.stiffness = lambda: reads.append(1) or stiffness()
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.001)
        client.ask(10)
        box.k = box.k * 0.5                                   # the step's Broyden update, as the box has it
        reads.clear()
        first, second = client.ask(13)[3], client.ask(13)[3]
        assert first == second == pytest.approx(0.5 * K_X) and len(reads) == 1
        client.close()
    finally:
        server.stop()


def test_the_force_at_the_trial_reads_the_jacobian_once_a_step_and_the_tangent_is_that_one(box, server):
    reads = []
    stiffness = box.stiffness
    box.stiffness = lambda: reads.append(1) or stiffness()
    client = BinaryClient(server.port)
    client.ask(10)                                            # the session is open (its initial read)
    for step in range(1, 4):
        reads.clear()
        client.send(3, 0.0, 0.001 * step)
        client.ask(10)
        first, second = client.ask(13)[3], client.ask(13)[3]
        assert first == second == pytest.approx(K_X) and len(reads) == 1
    client.close()


def test_an_unforeseen_error_in_the_box_path_holds_the_box(box, server):
    def broken(target, modes):
        raise KeyError("converged")                           # e.g. a malformed answer from the backend

    box.step = broken
    client = BinaryClient(server.port)
    client.send(3, 0.0, 0.001)
    client.send(10)
    assert client.closed_by_server() and _ended(server)
    assert box.holds == ["binary gateway error"] and box.session is None
