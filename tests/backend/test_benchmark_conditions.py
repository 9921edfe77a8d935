"""The e-stop benchmark's conditions: a flood that did not happen, or a server that never answered
its warm-up, fails the benchmark (and ``lbcb-om bench``) instead of yielding figures."""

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
