"""Complete text-protocol sessions (DESIGN §7A) over TCP, against a linear-spring box:
messages in the recorded form (UI-SimCor's ids, ``%.10e`` values, ``\\r\\n`` and
ECLabVIEW's ``\\n``), a mixed proposal, a proposal with two address blocks, and
every NOK path leaving the box where it was."""

from __future__ import annotations

import math
import threading
import time

import pytest

from backend.gateway.access import AccessPolicy
from backend.gateway.text_protocol import CONTROL_POINT_ORDER, TextSession
from fakes import FakeRemoteBox, RunningTextServer

DISPLACEMENT = ["displacement"] * 6


@pytest.fixture
def box():
    return FakeRemoteBox()


@pytest.fixture
def gateway(box):
    with RunningTextServer(box) as running:
        yield running


def open_session(client) -> None:
    assert client.ask("open-session\tdummyOpenSession") == ["OK", "0", "dummyOpenSession", "open-session"]


def control_point(client) -> dict[tuple[str, str], float]:
    reply = client.ask("get-control-point\tdummyGetCP\tMDL-00-01:LBCB1")
    assert reply[:5] == ["OK", "0", "dummyGetCP", "MDL-00-01:LBCB1", "x"]
    triplets = reply[4:]
    assert len(triplets) == 36
    return {(triplets[k], triplets[k + 1]): float(triplets[k + 2]) for k in range(0, 36, 3)}


def test_a_recorded_session_moves_the_box_and_reports_the_control_point(gateway, box):
    client = gateway.connect()
    open_session(client)
    assert client.ask("set-parameter\tdummySetParam\tnstep\t0") == ["OK", "0", "dummySetParam", "set-parameter"]
    assert client.ask("get-parameter\tdummyGetParam\tMDL-00-01\tnstep")[-1] == "0"
    trans = "trans20080206155057.44"
    reply = client.ask(f"propose\t{trans}\tMDL-00-01\tx\tdisplacement\t1.0000000000e-03"
                       "\ty\tdisplacement\t-5.0000000000e-04\tz\trotation\t2.0000000000e-03")
    assert reply == ["OK", "0", trans, "propose", "Accepted"]
    assert box.steps == []                               # proposing moves nothing
    assert client.ask(f"execute\t{trans}") == ["OK", "0", trans, "execute", "Done"]
    assert box.steps == [([1e-3, -5e-4, 0.0, 0.0, 0.0, 2e-3], DISPLACEMENT)]
    point = control_point(client)
    assert [key for key in point] == list(CONTROL_POINT_ORDER)
    assert point["x", "displacement"] == pytest.approx(1e-3)
    assert point["z", "rotation"] == pytest.approx(2e-3)
    assert point["x", "force"] == pytest.approx(1e3)       # 1 kN/mm spring
    assert client.ask("close-session\tdummyClose") == ["OK", "0", "dummyClose", "close-session"]
    assert client.read_line() is None                   # the server closes the connection
    assert box.session is None


def test_values_are_written_as_percent_10e(gateway, box):
    client = gateway.connect()
    open_session(client)
    reply = client.ask("get-control-point\tcp1\tMDL-00-01")
    assert reply[6] == "0.0000000000e+00"


def test_eclabview_line_ends_and_capital_e(gateway, box):
    client = gateway.connect()
    client.ask("open-session\tOpenFresco", end="\n")
    assert client.ask("propose\tt1\tMDL-00-01\tx\tdisplacement\t2.5000000000E-03", end="\n")[0] == "OK"
    assert client.ask("execute\tt1", end="\n")[0] == "OK"
    assert box.pose[0] == pytest.approx(2.5e-3)


def test_a_mixed_proposal_puts_z_in_load_control(gateway, box):
    client = gateway.connect()
    open_session(client)
    reply = client.ask("propose\tmixed1\tMDL-00-01\tx\tdisplacement\t2.0000000000e-03"
                       "\tz\tforce\t5.0000000000e+03")
    assert reply[-1] == "Accepted"
    assert client.ask("execute\tmixed1")[-1] == "Done"
    target, modes = box.steps[-1]
    assert modes == ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    assert target[2] == 5e3
    point = control_point(client)
    assert point["z", "force"] == pytest.approx(5e3)
    assert point["z", "displacement"] == pytest.approx(5e3 / 1e7)


def test_a_proposal_with_two_address_blocks(gateway, box):
    client = gateway.connect()
    open_session(client)
    reply = client.ask("propose\ttwo\tMDL-00-01\tx\tdisplacement\t1.0000000000e-03\tx\trotation\t1.0000000000e-03"
                       "\tMDL-00-01:LBCB1\ty\tdisplacement\t-1.0000000000e-03\tz\tmoment\t1.0000000000e+01")
    assert reply[-1] == "Accepted"
    assert client.ask("execute\ttwo")[-1] == "Done"
    target, modes = box.steps[-1]
    assert target == [1e-3, -1e-3, 0.0, 1e-3, 0.0, 10.0]
    assert modes[5] == "load" and modes[:5] == ["displacement"] * 5


def test_unnamed_dofs_keep_the_previous_target_and_mode(gateway, box):
    client = gateway.connect()
    open_session(client)
    client.ask("propose\ta\tMDL-00-01\tx\tdisplacement\t1.0e-3\tz\tforce\t1.0e3")
    client.ask("execute\ta")
    client.ask("propose\tb\tMDL-00-01\ty\tdisplacement\t2.0e-3")
    assert client.ask("execute\tb")[-1] == "Done"
    target, modes = box.steps[-1]
    assert target[:3] == [1e-3, 2e-3, 1e3] and modes[2] == "load"


def test_cancel_drops_the_proposal(gateway, box):
    client = gateway.connect()
    open_session(client)
    client.ask("propose\tc1\tMDL-00-01\tx\tdisplacement\t1.0e-3")
    assert client.ask("cancel\tc1") == ["OK", "0", "c1", "cancel"]
    assert client.ask("execute\tc1")[0] == "NOK"
    assert box.steps == []


REFUSED_PROPOSALS = {
    "outside a limit": "MDL-00-01\tx\tdisplacement\t3.0000000000e-02",
    "load outside a limit": "MDL-00-01\tz\tforce\t1.0000000000e+05",
    "NaN": "MDL-00-01\tx\tdisplacement\tnan",
    "Inf": "MDL-00-01\tx\tdisplacement\tinf",
    "-Inf": "MDL-00-01\tx\tforce\t-Infinity",
    "not a number": "MDL-00-01\tx\tdisplacement\t1.0e-3x",
    "unknown address": "MDL-00-02\tx\tdisplacement\t1.0e-3",
    "unknown box": "MDL-00-01:LBCB2\tx\tdisplacement\t1.0e-3",
    "not an address": "LBCB1\tx\tdisplacement\t1.0e-3",
    "unknown axis": "MDL-00-01\tw\tdisplacement\t1.0e-3",
    "unknown quantity": "MDL-00-01\tx\tvelocity\t1.0e-3",
    "missing value": "MDL-00-01\tx\tdisplacement",
    "no axis": "MDL-00-01",
    "a DOF twice": "MDL-00-01\tx\tdisplacement\t1.0e-3\tx\tforce\t1.0",
    "one good block, one bad": "MDL-00-01\tx\tdisplacement\t1.0e-3\tMDL-00-01\ty\tdisplacement\tnan",
}


@pytest.mark.parametrize("body", REFUSED_PROPOSALS.values(), ids=REFUSED_PROPOSALS.keys())
def test_every_refused_proposal_is_nok_and_its_execute_too(gateway, box, body):
    client = gateway.connect()
    open_session(client)
    reply = client.ask(f"propose\tbad1\t{body}")
    assert reply[:3] == ["NOK", "0", "bad1"] and len(reply) == 4 and reply[3]
    reply = client.ask("execute\tbad1")
    assert reply[:3] == ["NOK", "0", "bad1"] and "refused" in reply[3]
    assert box.steps == [] and box.pose.tolist() == [0.0] * 6


SESSIONLESS_OR_MALFORMED = {
    "propose before open-session": "propose\tt\tMDL-00-01\tx\tdisplacement\t1.0e-3",
    "unknown command": "query\tq1",
    "no id": "execute",
    "empty token": "execute\t\tt",
    "control characters": "execute\tt\x01",
}


@pytest.mark.parametrize("line", SESSIONLESS_OR_MALFORMED.values(), ids=SESSIONLESS_OR_MALFORMED.keys())
def test_malformed_or_out_of_order_messages_are_nok_and_move_nothing(gateway, box, line):
    client = gateway.connect()
    assert client.ask(line)[0] == "NOK"
    assert client.ask("open-session\tafter")[0] == "OK"      # the connection stays usable
    assert box.steps == []


def test_execute_of_an_unknown_transaction_and_a_second_pending_proposal(gateway, box):
    client = gateway.connect()
    open_session(client)
    assert client.ask("execute\tnever")[:3] == ["NOK", "0", "never"]
    client.ask("propose\tp1\tMDL-00-01\tx\tdisplacement\t1.0e-3")
    assert client.ask("propose\tp2\tMDL-00-01\tx\tdisplacement\t2.0e-3")[:3] == ["NOK", "0", "p2"]
    assert client.ask("execute\tp2")[0] == "NOK"
    assert box.steps == []
    assert client.ask("execute\tp1")[-1] == "Done"


def test_one_remote_controller_at_a_time(gateway, box):
    first, second = gateway.connect(), gateway.connect()
    open_session(first)
    reply = second.ask("open-session\tsecond")
    assert reply[0] == "NOK" and "another remote session" in reply[3]
    first.ask("close-session\tbye")
    assert second.ask("open-session\tsecond")[0] == "OK"


def test_remote_control_not_enabled_refuses_open_session(box):
    box.remote_enabled = False
    with RunningTextServer(box) as gateway:
        reply = gateway.connect().ask("open-session\ts")
    assert reply[0] == "NOK" and "not enabled" in reply[3]


def test_the_local_estop_wins(gateway, box):
    client = gateway.connect()
    open_session(client)
    client.ask("propose\te1\tMDL-00-01\tx\tdisplacement\t1.0e-3")
    box.estop()
    reply = client.ask("execute\te1")
    assert reply[:3] == ["NOK", "0", "e1"] and "e-stop" in reply[3]
    assert box.steps == []


def test_the_api_key_is_required_when_configured(box):
    with RunningTextServer(box, AccessPolicy(api_key="s3cret")) as gateway:
        client = gateway.connect()
        assert client.ask("open-session\ts")[0] == "NOK"
        assert client.ask("open-session\ts\twrong")[0] == "NOK"
        assert client.ask("open-session\ts\ts3cret")[0] == "OK"


def test_a_client_outside_the_allow_list_is_refused(box):
    with RunningTextServer(box, AccessPolicy(allowed_clients=("10.0.0.0/8",))) as gateway:
        client = gateway.connect()
        assert client.read_line().startswith("NOK")
        assert client.read_line() is None
    assert box.session is None


def test_the_idle_timeout_holds_the_box_and_ends_the_session(box):
    # 1 s: more than a loaded machine takes between the connect and the session's request
    with RunningTextServer(box, AccessPolicy(idle_timeout_s=1.0)) as gateway:
        client = gateway.connect()
        open_session(client)
        reply = client.read_line()
        assert reply.startswith("NOK") and "idle timeout" in reply
        assert client.read_line() is None
    assert box.holds == ["idle timeout"] and box.session is None


def test_a_disconnect_ends_the_session_and_holds(gateway, box):
    client = gateway.connect()
    open_session(client)
    client.close()
    for _ in range(200):
        if box.session is None:
            break
        time.sleep(0.01)
    assert box.session is None and box.holds == ["remote client disconnected"]


def test_a_disconnect_mid_step_leaves_the_box_holding():
    release = threading.Event()

    class SlowBox(FakeRemoteBox):
        def step(self, target, modes):
            release.wait(10)
            return super().step(target, modes)

        def hold(self, reason):
            super().hold(reason)
            release.set()

    box = SlowBox()
    with RunningTextServer(box) as gateway:
        client = gateway.connect()
        open_session(client)
        client.ask("propose\tslow\tMDL-00-01\tx\tdisplacement\t1.0e-3")
        client.send("execute\tslow")
        time.sleep(0.05)
        client.close()
        assert release.wait(10)
        for _ in range(500):
            if box.session is None:
                break
            time.sleep(0.01)
    assert box.holds[0] == "remote client disconnected mid-step"
    assert box.session is None


def test_a_step_that_does_not_converge_is_nok():
    from backend.gateway.remote_box import StepResult

    class StuckBox(FakeRemoteBox):
        def step(self, target, modes):
            result = super().step(target, modes)
            return StepResult(result.measured, result.loads, converged=False)

    session = TextSession(StuckBox(), "127.0.0.1:1")
    session.handle("open-session\ts")
    session.handle("propose\tt\tMDL-00-01\tx\tdisplacement\t1.0e-3")
    reply = session.handle("execute\tt").split("\t")
    assert reply[:3] == ["NOK", "0", "t"] and "converge" in reply[3]


def test_parsing_keeps_values_exact():
    box = FakeRemoteBox()
    session = TextSession(box, "127.0.0.1:1")
    session.handle("open-session\ts")
    value = 1.2345678901e-3
    session.handle(f"propose\tt\tMDL-00-01\ty\tdisplacement\t{value:.10e}")
    session.handle("execute\tt")
    assert box.steps[0][0][1] == value and not math.isnan(box.pose[1])


def test_a_backend_that_stops_answering_gets_nok_and_frees_the_session():
    from backend.gateway.remote_box import RemoteRefused

    class AwayBox(FakeRemoteBox):
        away = False

        def measured(self):
            if self.away:
                raise RemoteRefused("the backend did not answer")
            return super().measured()

        def hold(self, reason):
            if self.away:
                raise RemoteRefused("the backend did not answer")
            super().hold(reason)

    box = AwayBox()
    with RunningTextServer(box) as gateway:
        client = gateway.connect()
        open_session(client)
        box.away = True
        reply = client.ask("get-control-point\tcp\tMDL-00-01")
        assert reply[:3] == ["NOK", "0", "cp"] and "did not answer" in reply[3]
        client.close()                              # its hold fails: the session is released anyway
        deadline = time.monotonic() + 10
        while box.session is not None and time.monotonic() < deadline:
            time.sleep(0.01)
        box.away = False
        assert gateway.connect().ask("open-session\tnext")[0] == "OK"
