"""The gateway in front of a station of several boxes: each box a control point of the text
protocol (``MDL-00-01:LBCB1`` = A, ``:LBCB2`` = B), a proposal naming several boxes stepping
them at once, the binary mapping's ``box``, the link's box argument, one session holding (and
one hold holding) the whole station. Against linear-spring boxes (``fakes.FakeRemoteBox``);
``test_station_gateway.py`` runs both protocols against a served two-box station."""

from __future__ import annotations

import socket
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from binary_client import BinaryClient, wait_until
from fakes import DEFAULT_STIFFNESS, FakeRemoteBox

from backend.core.config import Settings
from backend.gateway.access import AccessPolicy, SingleController
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import MappingError, mapping_from_dict
from backend.gateway.remote_box import BOX_IDS, BackendRemoteBox, RemoteRefused, on_box
from backend.gateway.step_watch import ClientGoneMidStep, WatchedBox
from backend.gateway.text_protocol import ADDRESSES, TextSession
from backend.runtime import gateway_link
from backend.runtime.gateway_link import GatewayLink
from backend.runtime.station import Station
from control_worker.station import config as station_config
from control_worker.station.config import StationBox, StationConfig

DISPLACEMENT = ["displacement"] * 6
#: How long a box's step waits for the other box's step to be under way too, s.
MEET_TIMEOUT_S = 30.0


class FakeStation:
    """Boxes A and B, each a linear spring, behind one ``RemoteBox``: one session for both,
    ``hold`` holds both, the box calls address ``box`` (A when absent). With ``meet``, each
    step waits until the other box's step is under way too (steps one after the other
    break it)."""

    def __init__(self, meet: threading.Barrier | None = None):
        self.on = {box: FakeRemoteBox() for box in ("A", "B")}
        self.meet = meet
        self.hold_reasons: list[str] = []
        self.release = threading.Event()
        self.release.set()

    def open(self, client, session):
        for box in self.on.values():
            box.open(client, session)

    def close(self):
        for box in self.on.values():
            box.close()

    def hold(self, reason):
        self.hold_reasons.append(reason)
        for box in self.on.values():
            box.hold(reason)

    def boxes(self):
        return list(self.on)

    def check(self, target, modes, box="A"):
        self.on[box].check(target, modes)

    def step(self, target, modes, box="A"):
        if self.meet is not None:
            self.meet.wait(MEET_TIMEOUT_S)
        self.release.wait(MEET_TIMEOUT_S)
        return self.on[box].step(target, modes)

    def measured(self, box="A"):
        return self.on[box].measured()

    def stiffness(self, box="A"):
        return self.on[box].stiffness()


def _session(station) -> TextSession:
    session = TextSession(SingleController(station), "127.0.0.1:5000", boxes=("A", "B"))
    assert session.handle("open-session\ts1").startswith("OK")
    return session


def _control_point(session, address) -> list[float]:
    return [float(v) for v in session.handle(f"get-control-point\tcp\t{address}").split("\t")[4:][2::3]]


def test_the_box_ids_are_the_stations():
    assert BOX_IDS == station_config.BOX_IDS
    assert ADDRESSES == {"MDL-00-01": "A", "MDL-00-01:LBCB1": "A", "MDL-00-01:LBCB2": "B", "MDL-00-01:LBCB3": "C"}


def test_a_proposal_naming_two_boxes_steps_both_at_once_and_each_answers_its_own_point():
    meet = threading.Barrier(2)
    station = FakeStation(meet)
    session = _session(station)
    reply = session.handle("propose\tt1\tMDL-00-01:LBCB1\tx\tdisplacement\t1.0e-3"
                           "\tMDL-00-01:LBCB2\ty\tdisplacement\t-2.0e-3\tz\tforce\t3.0e+03")
    assert reply == "OK\t0\tt1\tpropose\tAccepted"
    assert session.handle("execute\tt1") == "OK\t0\tt1\texecute\tDone"
    assert not meet.broken                            # stepped one after the other, the barrier breaks
    point_b = _control_point(session, "MDL-00-01:LBCB2")
    assert point_b[1] == pytest.approx(-2.0e-3) and point_b[8] == pytest.approx(3.0e3)
    assert _control_point(session, "MDL-00-01")[0] == pytest.approx(1.0e-3)         # the module alone: box A
    assert station.on["A"].steps == [([1.0e-3, 0, 0, 0, 0, 0], DISPLACEMENT)]
    assert len(station.on["B"].steps) == 1
    station.meet = None
    assert session.handle("propose\tt2\tMDL-00-01:LBCB2\tx\tdisplacement\t5.0e-4").startswith("OK")
    assert session.handle("execute\tt2").startswith("OK")
    assert station.on["B"].steps[-1][0][:3] == [5.0e-4, -2.0e-3, 3.0e3]       # B's other DOFs as it had them
    assert len(station.on["A"].steps) == 1


def test_a_box_the_station_lacks_is_an_unknown_address_and_nothing_moves():
    station = FakeStation()
    session = _session(station)
    reply = session.handle("propose\tt1\tMDL-00-01:LBCB1\tx\tdisplacement\t1.0e-3"
                           "\tMDL-00-01:LBCB3\tx\tdisplacement\t1.0e-3")
    assert reply.startswith("NOK\t0\tt1\tunknown address MDL-00-01:LBCB3: a box this station does not have")
    assert "MDL-00-01:LBCB2" in reply
    assert session.handle("get-control-point\tcp\tMDL-00-01:LBCB3").startswith("NOK")
    assert station.on["A"].steps == station.on["B"].steps == []


def test_a_box_that_refuses_is_named_and_the_other_keeps_where_its_step_left_it():
    station = FakeStation()
    session = _session(station)
    assert session.handle("propose\tt1\tMDL-00-01:LBCB1\tx\tdisplacement\t1.0e-3"
                          "\tMDL-00-01:LBCB2\tx\tdisplacement\t1.0e-3").startswith("OK")
    station.on["B"].estop()
    assert session.handle("execute\tt1") == "NOK\t0\tt1\tbox B: e-stop"
    assert station.on["B"].steps == [] and len(station.on["A"].steps) == 1
    assert session.handle("propose\tt2\tMDL-00-01:LBCB1\ty\tdisplacement\t1.0e-3").startswith("OK")
    assert session.handle("execute\tt2").startswith("OK")
    assert station.on["A"].steps[-1][0][:2] == [1.0e-3, 1.0e-3]
    station.on["B"].estopped = False
    assert session.handle("propose\tt3\tMDL-00-01:LBCB2\ty\tdisplacement\t1.0e-3").startswith("OK")
    assert session.handle("execute\tt3").startswith("OK")
    assert station.on["B"].steps[-1][0][:2] == [0.0, 1.0e-3]           # its refused x never became its target


def test_the_session_ending_holds_every_box_once_and_releases_the_station():
    station = FakeStation()
    session = _session(station)
    session.end("remote client disconnected")
    assert station.hold_reasons == ["remote client disconnected"]
    assert all(box.session is None and box.holds == ["remote client disconnected"] for box in station.on.values())


def test_two_boxes_stepping_when_the_client_goes_are_held_once():
    station = FakeStation()
    station.release.clear()
    server, client = socket.socketpair()
    watched = WatchedBox(station, server, "client", "remote client disconnected mid-step")
    gone = []

    def step(box):
        try:
            on_box(watched, box).step([0.0] * 6, DISPLACEMENT)
        except ClientGoneMidStep:
            gone.append(box)

    threads = [threading.Thread(target=step, args=(box,)) for box in ("A", "B")]
    for thread in threads:
        thread.start()
    client.close()
    assert wait_until(lambda: station.hold_reasons)
    station.release.set()
    for thread in threads:
        thread.join(MEET_TIMEOUT_S)
    assert sorted(gone) == ["A", "B"] and station.hold_reasons == ["remote client disconnected mid-step"]
    server.close()


def test_the_binary_mapping_names_its_box():
    spec = {"element_dofs": 2, "transform": {"x": [-1, 1]}}
    assert mapping_from_dict(spec).box == "A" and mapping_from_dict({**spec, "box": "B"}).box == "B"
    with pytest.raises(MappingError, match=r"box must be a station box id \(A, B, C\), not 'D'"):
        mapping_from_dict({**spec, "box": "D"})


def _binary_server(station, mapping, boxes=("A", "B")):
    server = BinaryServer(SingleController(station), mapping, port=0, policy=AccessPolicy(), boxes=boxes)
    server.start()
    return server


def test_a_binary_session_steps_the_box_of_its_mapping():
    station = FakeStation()
    mapping = mapping_from_dict({"element_dofs": 2, "transform": {"x": [-1, 1]}, "box": "B"})
    server = _binary_server(station, mapping)
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.002, 0, 0, 0, 0, 0.01)
        force = client.ask(10)
        np.testing.assert_allclose(force[:2], [-DEFAULT_STIFFNESS[0, 0] * 0.002, DEFAULT_STIFFNESS[0, 0] * 0.002])
        client.send(99)
        assert client.closed_by_server()
    finally:
        server.stop()
    assert [target[0] for target, _ in station.on["B"].steps] == [pytest.approx(0.002)]
    assert station.on["A"].steps == []


def test_a_binary_mapping_on_a_box_the_station_lacks_refuses_every_session_saying_so():
    station = FakeStation()
    server = _binary_server(station, mapping_from_dict({"element_dofs": 2, "transform": {"x": [-1, 1]},
                                                         "box": "C"}))
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 0.002, 0, 0, 0, 0, 0.01)
        assert np.all(np.isnan(client.ask(10)))
        assert wait_until(lambda: any("box C is not in this station (boxes: A, B)" in s.get("refused", "")
                                      for s in server.sessions()))
        client.send(99)
    finally:
        server.stop()
    assert station.on["A"].steps == station.on["B"].steps == [] and station.on["A"].session is None


# ---- the backend's end: the box a call addresses ------------------------------------------------
@pytest.fixture
def station_link(monkeypatch, tmp_path):
    """A ``GatewayLink`` over a two-box station whose ``remote_control`` records which box each
    call was carried out on."""
    seen: list[tuple[str, str]] = []

    def on(name):
        def call(view, *args, **kwargs):
            seen.append((name, view.box.id, *args[1:2]))
            if name == "measured":
                return [0.0] * 6, [0.0] * 6, None
            if name == "run_step":
                return {"measured": args[0], "loads": [0.0] * 6, "converged": True, "phase": "idle"}
            return {"holding": True} if name == "hold_remote" else {"accepted": True}
        return call

    monkeypatch.setattr(gateway_link, "remote_control", SimpleNamespace(
        **{name: on(name) for name in ("check_remote", "run_step", "measured", "hold_remote")}))
    state = SimpleNamespace(sessionmaker=lambda: _NoSession())
    state.station = Station(StationConfig(boxes=[StationBox(id="A"), StationBox(id="B")]),
                            Settings(data_dir=tmp_path), state)
    link = GatewayLink(state, "t0ken")
    link.start()
    yield BackendRemoteBox(link.path, "t0ken"), seen
    link.stop()


class _NoSession:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_the_link_carries_each_box_call_out_on_the_box_it_names(station_link):
    backend, seen = station_link
    assert backend.boxes() == ["A", "B"]
    on_box(backend, "B").step([1.0e-3] + [0.0] * 5, DISPLACEMENT)
    backend.measured()
    on_box(backend, "B").check([0.0] * 6, DISPLACEMENT)
    assert [(name, box) for name, box, *_ in seen] == [("run_step", "B"), ("measured", "A"), ("check_remote", "B")]
    with pytest.raises(RemoteRefused, match=r"no box 'C' in this station \(boxes: A, B\)"):
        backend.measured(box="C")
    with pytest.raises(RemoteRefused, match="bad arguments for step"):
        backend.step([0.0] * 6, DISPLACEMENT, box="D")
    seen.clear()
    backend.hold("idle timeout")
    assert seen == [("hold_remote", "A", "idle timeout (box A)"), ("hold_remote", "B", "idle timeout (box B)")]


def test_a_backend_of_one_box_names_it_and_refuses_another():
    state = SimpleNamespace()
    assert gateway_link._box_ids(state) == ["A"]
    assert gateway_link._on_box(state, "A") is state
    with pytest.raises(gateway_link.RemoteRefused, match=r"no box 'B' here: this backend runs one box \(A\)"):
        gateway_link._on_box(state, "B")
