"""The gateway's link to the backend: ``BackendRemoteBox`` (the gateway's end) and
``GatewayLink`` (the backend's): a Unix-domain socket only the backend's user can
reach, opened only with the gateway token, connections kept and reused, and every
failure a refusal (nothing is sent twice)."""

from __future__ import annotations

import json
import socket
import stat
import threading
from types import SimpleNamespace

import pytest

from backend.gateway.remote_box import BackendRemoteBox, RemoteRefused
from backend.runtime import gateway_link
from backend.runtime.gateway_link import GatewayLink
from backend.services.remote_control import RemoteControl

POSE = [0.001, 0.0, 0.0, 0.0, 0.0, 0.0]


class _Calls:
    """Stands in for ``remote_control``: records the calls, answers ``measured`` and
    ``step``, refuses ``check``, can hold a step until released or hang up."""

    def __init__(self):
        self.calls: list[str] = []
        self.step_entered, self.release = threading.Event(), threading.Event()
        self.release.set()

    def measured(self, state, args):
        self.calls.append("measured")
        return {"measured": POSE, "loads": [0.0] * 6, "stiffness": None}

    def check(self, state, args):
        self.calls.append("check")
        raise gateway_link.RemoteRefused("target outside the limits: x=1")

    def step(self, state, args):
        self.calls.append("step")
        self.step_entered.set()
        self.release.wait(10)
        return {"measured": args.target, "loads": [0.0] * 6, "converged": True, "phase": "idle"}


@pytest.fixture()
def link(monkeypatch):
    calls = _Calls()
    for name in ("measured", "check", "step"):
        schema, _ = gateway_link.CALLS[name]
        monkeypatch.setitem(gateway_link.CALLS, name, (schema, getattr(calls, name)))
    served = GatewayLink(SimpleNamespace(), "t0ken")
    served.start()
    served.calls = calls
    yield served
    calls.release.set()
    served.stop()


def _connections(link: GatewayLink) -> int:
    with link._lock:
        return len(link._connections)


def test_the_socket_is_the_backend_users_alone_and_goes_with_the_backend(link):
    path = link.path
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    link.stop()
    assert not path.parent.exists()


def test_calls_from_one_thread_share_one_connection(link):
    box = BackendRemoteBox(link.path, "t0ken")
    for _ in range(5):
        assert box.measured() == (POSE, [0.0] * 6)
    assert _connections(link) == 1 and link.calls.calls == ["measured"] * 5


def test_a_call_while_another_is_under_way_has_its_own_connection(link):
    box = BackendRemoteBox(link.path, "t0ken")
    link.calls.release.clear()
    stepping = threading.Thread(target=box.step, args=([0.0] * 6, ["displacement"] * 6))
    stepping.start()
    assert link.calls.step_entered.wait(10)
    assert box.measured()[0] == POSE                  # answered while the step runs
    link.calls.release.set()
    stepping.join(10)
    assert _connections(link) == 2
    box.measured()
    assert _connections(link) == 2                    # both kept for reuse, none added


def test_a_refusal_carries_the_backends_reason_and_the_link_stays_usable(link):
    box = BackendRemoteBox(link.path, "t0ken")
    with pytest.raises(RemoteRefused, match="outside the limits: x=1"):
        box.check([1.0] + [0.0] * 5, ["displacement"] * 6)
    assert box.measured()[0] == POSE and _connections(link) == 1


def test_arguments_the_call_does_not_take_are_refused_before_it_is_carried_out(link):
    box = BackendRemoteBox(link.path, "t0ken")
    with pytest.raises(RemoteRefused, match="bad arguments for step"):
        box._call("step", {"target": [0.0] * 5, "modes": ["displacement"] * 6})
    with pytest.raises(RemoteRefused, match="unknown call 'cancel_everything'"):
        box._call("cancel_everything", {})
    assert link.calls.calls == []


def test_a_wrong_token_is_refused_and_nothing_is_carried_out(link):
    with pytest.raises(RemoteRefused, match="only the gateway process"):
        BackendRemoteBox(link.path, "not-the-token").measured()
    with socket.socket(socket.AF_UNIX) as raw:        # a request in place of the token: closed unanswered
        raw.connect(str(link.path))
        raw.sendall(json.dumps({"call": "measured", "args": {}}).encode() + b"\n")
        assert b"linked" not in raw.makefile("rb").read()
    assert link.calls.calls == []


@pytest.mark.parametrize("line", [b"not json\n", b"[1, 2]\n", b"{" + b" " * gateway_link.MAX_LINE_BYTES + b"}\n"])
def test_a_malformed_or_oversized_request_closes_its_connection_and_the_link_serves_on(link, line):
    with socket.socket(socket.AF_UNIX) as raw:
        raw.connect(str(link.path))
        lines = raw.makefile("rb")
        raw.sendall(b'{"token": "t0ken"}\n')
        assert json.loads(lines.readline()) == {"linked": True}
        raw.sendall(line)
        assert lines.read() == b""                     # closed, nothing answered
    assert BackendRemoteBox(link.path, "t0ken").measured()[0] == POSE


def test_a_connection_dropped_without_an_answer_is_a_refusal_and_the_next_call_reconnects(link):
    box = BackendRemoteBox(link.path, "t0ken")
    box.measured()
    link.calls.release.clear()
    stepping: dict = {}

    def step() -> None:
        try:
            box.step([0.0] * 6, ["displacement"] * 6)
        except RemoteRefused as refused:
            stepping["refused"] = refused.reason

    thread = threading.Thread(target=step)
    thread.start()
    assert link.calls.step_entered.wait(10)
    with link._lock:
        connections = list(link._connections)
    for connection in connections:                   # the backend's end goes away mid-step
        gateway_link._shut(connection)
    thread.join(10)
    assert "did not answer" in stepping["refused"]
    link.calls.release.set()
    assert box.measured()[0] == POSE                  # a new connection
    assert link.calls.calls.count("step") == 1        # never resent


def test_a_backend_that_is_not_there_is_a_refusal(tmp_path):
    with pytest.raises(RemoteRefused, match="did not answer"):
        BackendRemoteBox(tmp_path / "no-such.sock", "t0ken").measured()


def test_the_backend_carries_out_a_call_with_its_remote_control_checks(tmp_path):
    """Not a stand-in: the link's own ``check`` refuses while no remote session holds control."""
    state = SimpleNamespace(remote_control=RemoteControl(enabled=True, token="t0ken"))
    served = GatewayLink(state, "t0ken")
    served.start()
    try:
        with pytest.raises(RemoteRefused, match="no remote session open"):
            BackendRemoteBox(served.path, "t0ken").check([0.0] * 6, ["displacement"] * 6)
    finally:
        served.stop()
