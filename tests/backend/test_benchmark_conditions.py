"""The benchmarks' conditions: a load that did not happen (a flood, clients, viewers, steps, a moving
box, a page that loaded and reconnected), or a server that never answered its warm-up, fails the
benchmark (and ``lbcb-om bench``) instead of yielding figures."""

from __future__ import annotations

import argparse

import pytest

from backend import benchmarks
from backend.benchmarks import BenchmarkConditionNotMet

ESTOP, IDLE = 7, 1


def test_a_flood_that_achieved_nothing_fails_the_benchmark():
    floors = benchmarks.flood_floors(viewers=200, logins_per_s=100.0)
    assert all(floor > 0 for floor in floors.values())
    nothing = {name: 0 for name in floors}
    with pytest.raises(BenchmarkConditionNotMet) as raised:
        benchmarks.check_flood(nothing, floors, {"estop_p95_ms_flood": 9.8})
    for name in floors:                                   # every shortfall is named
        assert name in str(raised.value)
    assert raised.value.figures == {"estop_p95_ms_flood": 9.8}


def test_a_flood_at_its_floors_passes_and_nan_does_not():
    floors = benchmarks.flood_floors(viewers=200, logins_per_s=100.0)
    benchmarks.check_flood(dict(floors), floors)
    with pytest.raises(BenchmarkConditionNotMet, match="logins_answered_per_s"):
        benchmarks.check_flood({**floors, "logins_answered_per_s": float("nan")}, floors)


class _Reader:
    """Shared memory that shows the e-stop phase at once."""

    def snapshot(self) -> dict:
        return {"phase": ESTOP}


class _Response:
    def read(self) -> bytes:
        return b"{}"


def _connections(failures: int):
    """A stand-in for ``http.client.HTTPConnection`` whose first ``failures`` connections time out
    on their first request; ``made`` lists every connection made."""
    made = []

    class Connection:
        def __init__(self, host, timeout):
            self.fails = len(made) < failures
            self.requests = []
            made.append(self)

        def request(self, method, path, headers=None):
            if self.fails:
                raise TimeoutError("timed out")
            self.requests.append((method, path))

        def getresponse(self):
            return _Response()

        def close(self):
            pass

    return Connection, made


def _probe() -> benchmarks._EstopProbe:
    return benchmarks._EstopProbe(_Reader(), ESTOP, IDLE, "127.0.0.1:1", ws=None, authorization="Bearer t",
                                  command=lambda method, **params: {})


def test_the_rest_warm_up_is_tried_again_after_a_timeout(monkeypatch):
    connection, made = _connections(failures=1)
    waits = []
    monkeypatch.setattr(benchmarks.http.client, "HTTPConnection", connection)
    monkeypatch.setattr(benchmarks.time, "sleep", waits.append)
    elapsed_ms = _probe()._one("rest")
    assert 0 <= elapsed_ms < benchmarks.ESTOP_TIMEOUT_S * 1e3
    assert len(made) == 2 and waits and waits[0] > 0            # a fresh connection, after a pause
    assert made[1].requests == [("GET", "/api/no-such-page"), ("POST", "/api/commands/estop")]


def test_a_warm_up_never_answered_fails_with_the_reason(monkeypatch):
    connection, made = _connections(failures=99)
    waits = []
    monkeypatch.setattr(benchmarks.http.client, "HTTPConnection", connection)
    monkeypatch.setattr(benchmarks.time, "sleep", waits.append)
    with pytest.raises(BenchmarkConditionNotMet, match="warm-up"):
        _probe()._one("rest")
    assert len(made) == benchmarks.WARMUP_TRIES >= 2
    assert waits == sorted(waits) and waits[-1] > waits[0]      # backing off


def test_bench_fails_with_the_reason_when_a_condition_is_not_met(monkeypatch, capsys):
    from backend.cli import bench_cmd

    def flood_that_did_not_happen(**_):
        raise BenchmarkConditionNotMet("the flood fell short", {"estop_p95_ms_flood": 9.8})

    monkeypatch.setitem(bench_cmd.BENCHMARKS, "estop", flood_that_did_not_happen)
    code = bench_cmd.run(argparse.Namespace(only=["estop"], seconds=30.0, json=False))
    out, err = capsys.readouterr()
    assert code == 1
    assert "the flood fell short" in err and "estop_p95_ms_flood" in out


# ---- every benchmark that claims a condition checks it ------------------------------------------------

def test_the_exception_is_the_one_module_both_packages_raise():
    from control_worker import benchmark_conditions

    assert BenchmarkConditionNotMet is benchmark_conditions.BenchmarkConditionNotMet
    assert benchmark_conditions.below({"a": 1.0, "b": float("nan")}, {"a": 1.0, "b": 0.0, "c": 0.0}) == [
        "b nan < 0.0", "c nan < 0.0"]                    # NaN and missing are short


# telemetry: N clients, each connected and receiving

def _client(samples: int, connected: bool = True, error: str | None = None) -> dict:
    return {"connected": connected, "history": connected, "samples": samples, "error": error}


def test_telemetry_clients_that_all_received_pass_and_one_short_fails():
    floor = benchmarks.client_floor(2.0)
    assert floor == 20                                   # half of 20 Hz over 2 s
    benchmarks.check_clients(10, [_client(floor)] * 10, 2.0)
    with pytest.raises(BenchmarkConditionNotMet, match="1 received fewer than 20 samples"):
        benchmarks.check_clients(10, [_client(40)] * 9 + [_client(floor - 1)], 2.0, figures={"p95_ms_10": 3.0})


def test_telemetry_clients_refused_past_one_sessions_cap_fail():
    """The old benchmark's clients shared one login session: its socket cap closed all but 8 of 10."""
    refused = "client 8: ConnectionClosedError: received 1013 (try again later) too many sockets open"
    clients = [_client(40)] * 8 + [_client(0, connected=False, error=refused)] * 2
    with pytest.raises(BenchmarkConditionNotMet) as raised:
        benchmarks.check_clients(10, clients, 2.0, figures={"p95_ms_10": 3.0})
    assert "8 of 10 connected" in str(raised.value) and "1013" in str(raised.value)
    assert raised.value.figures == {"p95_ms_10": 3.0}


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_telemetry_clients_prevented_from_connecting_fail_the_check():
    import asyncio

    url = f"ws://127.0.0.1:{_free_port()}/ws/telemetry"           # nothing listens there
    latencies, clients = asyncio.run(benchmarks._clients(url, ["t1", "t2"], 2, 0.2))
    assert latencies == [] and not any(c["connected"] for c in clients)
    assert all("client" in c["error"] for c in clients)
    with pytest.raises(BenchmarkConditionNotMet, match="0 of 2 connected"):
        benchmarks.check_clients(2, clients, 0.2)


def _hub(samples_hz: float):
    """A stand-in ``/ws/telemetry``: the history, then samples at ``samples_hz`` (0: none)."""
    import asyncio
    import json
    import time

    from websockets.exceptions import ConnectionClosed

    async def handler(ws):
        await ws.recv()
        await ws.send(json.dumps({"type": "history", "values": {}}))
        try:
            while samples_hz:
                await ws.send(json.dumps({"type": "sample", "values": {"wall_time": time.time()}}))
                await asyncio.sleep(1 / samples_hz)
        except ConnectionClosed:
            pass
        await ws.wait_closed()

    return handler


@pytest.mark.parametrize("samples_hz, passes", [(40.0, True), (0.0, False)])
def test_telemetry_clients_of_a_hub_that_sends_nothing_fail(samples_hz, passes):
    import asyncio

    from websockets.asyncio.server import serve

    async def measure():
        async with serve(_hub(samples_hz), "127.0.0.1", 0) as server:
            port = server.sockets[0].getsockname()[1]
            return await benchmarks._clients(f"ws://127.0.0.1:{port}/", ["a", "b", "c"], 3, 1.0)

    latencies, clients = asyncio.run(measure())
    assert all(c["connected"] and c["history"] for c in clients)
    if passes:
        benchmarks.check_clients(3, clients, 1.0)
        assert len(latencies) >= 3 * benchmarks.client_floor(1.0)
    else:
        with pytest.raises(BenchmarkConditionNotMet, match="3 received fewer than 10 samples"):
            benchmarks.check_clients(3, clients, 1.0)


def test_telemetry_fails_when_the_box_stopped_moving():
    benchmarks._check_moving({"phase": "function-generator"}, "with 50 clients", {})
    with pytest.raises(BenchmarkConditionNotMet, match="not moving.*'idle'"):
        benchmarks._check_moving({"phase": "idle"}, "with 50 clients", {})


# loop: the worker ticked through its window, moving the box

def test_loop_fails_without_ticks_or_without_the_sine():
    from control_worker.benchmarks import LOOP_MOVING_PHASE, check_loop

    check_loop(1000, 2.0, LOOP_MOVING_PHASE)                        # half of 2000 ticks
    with pytest.raises(BenchmarkConditionNotMet, match="counted 999 ticks"):
        check_loop(999, 2.0, LOOP_MOVING_PHASE)
    with pytest.raises(BenchmarkConditionNotMet, match="not moving under the function generator"):
        check_loop(2000, 2.0, "idle")


# dashboard: the page loaded, was fed, its charts redrawn, and it reconnected by itself

def _dashboard(**changes) -> dict:
    return {"samples_per_s": 19.8, "chart_redraws_each": [198, 197, 198], "reconnected": True,
            "page_reloaded": False, **changes}


@pytest.mark.parametrize("changes, reason", [
    ({"samples_per_s": 0.0}, "received 0.0 samples/s, fewer than 10.0"),
    ({"chart_redraws_each": [198, 0, 198]}, "#monitor-cartesian-chart was redrawn 0 times"),
    ({"chart_redraws_each": [198, 197, None]}, "#monitor-xy-chart was not on the page"),
    ({"reconnected": False}, "showed no new values"),
    ({"page_reloaded": True}, "did not reconnect by itself"),
])
def test_dashboard_fails_when_what_it_claims_did_not_happen(changes, reason):
    from backend.dashboard_bench import check_dashboard

    check_dashboard(_dashboard(), 10.0)
    with pytest.raises(BenchmarkConditionNotMet, match=reason):
        check_dashboard(_dashboard(**changes), 10.0)


# gateway: every step asked was completed and reached the box

class _FakeServed:
    """``_ServedBox`` without a server: each session completes ``completed`` steps that all moved."""

    def __init__(self, completed: dict):
        self.completed = completed

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def text_steps(self, steps):
        return [0.002] * self.completed.get("text", steps)

    def binary_steps(self, steps):
        return [0.002] * self.completed.get("binary", steps)

    def motions(self, count, session="served", figures=None):
        return [0.001] * count

    def scheduling(self):
        return {"serve": "normal scheduling", "gateway": "normal scheduling", "worker": "normal scheduling"}


class _FakeLoad:
    """``CpuLoad`` without spinners, for a fake served box: a load that happened."""

    def __init__(self, processes: int):
        self.processes = processes

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        pass

    def figures(self) -> dict:
        return {"load_processes": self.processes, "load_nice": 0, "load_window_s": 1.0,
                "load_cpus_busy": 2.0, "load_runnable_mean": float(self.processes)}


def test_a_gateway_run_whose_text_client_did_nothing_fails(monkeypatch):
    from backend.gateway import bench

    monkeypatch.setattr(bench, "_ServedBox", lambda: _FakeServed({"text": 0}))
    monkeypatch.setattr(bench, "CpuLoad", _FakeLoad)
    with pytest.raises(BenchmarkConditionNotMet, match=r"text \(served\) figures are not over 10 steps: 0 of 10"):
        bench.gateway(steps=10)


def test_a_gateway_run_whose_protocol_steps_never_reached_the_box_fails(monkeypatch):
    from backend.gateway import bench

    monkeypatch.setattr(bench, "_ServedBox", lambda: _FakeServed({}))
    monkeypatch.setattr(bench, "CpuLoad", _FakeLoad)
    figures = bench.gateway(steps=10)                            # the protocol layers alone, for real
    assert figures["text_protocol_p95_ms"] > 0 and figures["binary_protocol_p95_ms"] > 0
    monkeypatch.setattr(bench, "_text_session", lambda sock, steps, box: [0.001] * steps)   # never steps
    with pytest.raises(BenchmarkConditionNotMet, match=r"text \(protocol\).*0 of 10 steps reached the box"):
        bench.gateway(steps=10)
    monkeypatch.setattr(bench, "_text_session", lambda sock, steps, box: [])
    with pytest.raises(BenchmarkConditionNotMet, match="0 of 10 steps completed"):
        bench.gateway(steps=10)


def test_gateway_motions_stored_short_or_unmoved_fail(monkeypatch):
    from backend.gateway import bench

    served = object.__new__(bench._ServedBox)
    served._seen_seq = 0
    stored = [(1, {"wall_s": 0.1}), (2, {"wall_s": 0.0})]
    served._stored_steps = lambda after_seq: stored
    with pytest.raises(BenchmarkConditionNotMet, match="2 of 3 steps stored"):
        served.motions(3, "text (served)", timeout_s=0.05)
    served._seen_seq = 0
    with pytest.raises(BenchmarkConditionNotMet, match="1 stored steps took no time"):
        served.motions(2, "text (served)")


# bridge: the whole record, on the box under mixed-mode control

def test_bridge_fails_when_steps_are_missing_or_no_box_ran():
    from backend.hybrid.bridge_bench import check_bridge

    check_bridge(1990, 1990, 1, 53.5)
    with pytest.raises(BenchmarkConditionNotMet, match="1989 of 1990 steps completed"):
        check_bridge(1990, 1989, 1, 53.5)
    with pytest.raises(BenchmarkConditionNotMet, match="no experimental substructure holds a load"):
        check_bridge(1990, 1990, 0, 0.0)


def test_a_bridge_run_stopped_early_fails(monkeypatch):
    from backend.hybrid import bridge_bench

    real_run = bridge_bench.run
    monkeypatch.setattr(bridge_bench, "run", lambda simulation: real_run(simulation, should_stop=lambda: True))
    with pytest.raises(BenchmarkConditionNotMet, match="0 of 2 steps completed") as raised:
        bridge_bench.bridge(steps=2)
    assert raised.value.figures["steps"] == 0 and raised.value.figures["steps_asked"] == 2


# telemetry_fairness: every viewer socket open and receiving, the viewers' load on the server

def _fairness(**changes) -> dict:
    return {"viewer_sockets": 300, "viewer_sockets_open": 300, "viewer_sockets_receiving": 300,
            "viewer_messages_per_s": 950.0, **changes}


@pytest.mark.parametrize("changes, reason", [
    ({"viewer_sockets_open": 299}, "299 were open at the window's end"),
    ({"viewer_sockets_open": 0, "viewer_process_alive": False}, r"0 were open .*\(the viewer process had ended\)"),
    ({"viewer_sockets_receiving": 0}, "0 received samples in it"),
    ({"viewer_messages_per_s": 10.0}, "received 10.0 messages/s together, fewer than 50"),
])
def test_fairness_fails_when_the_viewers_were_not_all_there(changes, reason):
    from backend import telemetry_fairness_bench as fairness

    assert fairness.VIEWER_MESSAGES_FLOOR_PER_S == 50.0
    fairness.check_viewers(_fairness())
    with pytest.raises(BenchmarkConditionNotMet, match=reason) as raised:
        fairness.check_viewers(_fairness(**changes), ["socket 7: ConnectionClosedError"])
    assert "socket 7" in str(raised.value)
