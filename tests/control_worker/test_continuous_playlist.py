"""A playlist run as one continuous path by the worker: it never stops between rows, each row
is journaled as the step it was at its instant, and bad rows are refused before anything moves.
The motion is read from the simulated plant (``worker.daq.box``)."""

from __future__ import annotations

import json
import math
import time
import zlib

import numpy as np
import pytest

from control_worker.limits import LimitViolation
from control_worker.worker.config import WorkerConfig
from worker_harness import virtual_worker

ENTERED = {"initial_stiffness": np.diag([7.5e6, 7.5e6, 2.3e7, 2.3e5, 2.3e5, 4.9e4]).tolist()}
ROWS = 100
INTERVAL_S = 0.02


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path, WorkerConfig(heartbeat_timeout_s=0, mixed_mode=ENTERED))
    w.journal_path = tmp_path / "journal"          # where virtual_worker puts it
    yield w
    w.close()


def _sine_rows(amplitude_m: float = 1e-3, rows: int = ROWS, axial: float | None = None) -> list[dict]:
    out = []
    for k in range(1, rows + 1):
        target = [amplitude_m * math.sin(2 * math.pi * k / 50), 0, 0, 0, 0, 0]
        if axial is None:
            out.append({"target": target})
        else:
            target[2] = axial
            out.append({"target": target, "load_axes": ["z"]})
    return out


def _run(worker, max_ticks: int = 60_000) -> tuple[list[str], list[float]]:
    """Tick to the plan's end: the phases seen and the plant's true x each tick."""
    phases, xs = [], []
    for _ in range(max_ticks):
        if worker.plan is None:
            return phases, xs
        phases.append(worker.runner.phase)
        worker._tick(worker.clock.wait()[0])
        xs.append(float(worker.daq.box.pose[0]))
    raise AssertionError("the plan did not end")


def _journal(worker, kinds=("step", "mixed-step")) -> list[dict]:
    deadline = time.monotonic() + 10
    while True:
        entries = []
        for path in sorted(worker.journal_path.glob("journal-*.jsonl")):
            # The journal's thread may be writing a line: only whole lines (ended) are read.
            for line in path.read_bytes().split(b"\n")[:-1]:
                crc, _, payload = line.partition(b" ")
                assert crc == b"%08x" % zlib.crc32(payload)
                entries.append(json.loads(payload)["record"])
        records = [e for e in entries if e.get("kind") in kinds]
        if len(records) >= ROWS or time.monotonic() > deadline:
            return records
        worker._tick(worker.clock.wait()[0])          # the loop journals what it has published
        time.sleep(0.01)


def test_a_continuous_playlist_never_stops_between_rows_and_journals_each_row(worker):
    start = worker.runner.step_count
    answer = worker._playlist({"targets": _sine_rows(), "continuous": {"interval_s": INTERVAL_S}})
    assert answer["started"] == "playlist"
    phases, xs = _run(worker)
    assert set(phases) == {"continuous"}
    # the path takes ROWS intervals of 20 ticks: no hold at any row (ramp-hold would add its
    # convergence and hold at each of the 100)
    assert len(phases) == pytest.approx(ROWS * INTERVAL_S / worker.runner.daq.period_s, abs=25)
    speed = np.abs(np.diff(xs)) / worker.runner.daq.period_s
    middle = speed[200:-200]
    stopped = np.convolve(middle < 1e-4, np.ones(20), "valid") >= 20       # 20 ticks at rest in a row
    assert not stopped.any(), "the box stood still between two rows"
    assert worker.runner.step_count == start + ROWS
    records = _journal(worker)
    assert len(records) == ROWS and all(r["kind"] == "step" for r in records)
    assert [r["target"][0] for r in records] == pytest.approx([row["target"][0] for row in _sine_rows()])
    # from rest, the delay's fit and the integrator take the first half second to settle in
    errors = [abs(r["measured"][0] - r["target"][0]) for r in records[25:]]
    assert max(errors) < 1e-4
    assert worker._status({})["phase"] == "idle"


def test_a_continuous_playlist_holds_its_load_axis_and_journals_mixed_steps(worker):
    worker._playlist({"targets": _sine_rows(5e-4, axial=1500.0),
                      "continuous": {"interval_s": INTERVAL_S * 5}})
    _run(worker)
    records = _journal(worker)
    assert len(records) == ROWS and all(r["kind"] == "mixed-step" for r in records)
    assert all(r["modes"][2] == "load" for r in records)
    # the loop brings the axial load from zero to 1.5 kN over the first rows, then holds it
    assert max(abs(r["loads"][2] - 1500.0) for r in records[20:]) < 30.0


@pytest.mark.parametrize("rows, says", [
    ([{"target": [1e-3, 0, 0, 0, 0, 0]}, {"target": [0, 0, 1500.0, 0, 0, 0], "load_axes": ["z"]}],
     "same DOFs in load control"),
    ([{"target": [0.005, 0, 0, 0, 0, 0]}], "too fast .* the shortest interval it can take is"),
])
def test_bad_rows_are_refused_before_anything_moves(worker, rows, says):
    for _ in range(200):                            # settled after the start-up
        worker._tick(worker.clock.wait()[0])
    before = worker.daq.box.pose.copy()
    with pytest.raises(ValueError, match=says):
        worker._playlist({"targets": rows, "continuous": {"interval_s": 0.05}})
    assert worker.plan is None and worker.runner.activity is None
    for _ in range(50):
        worker._tick(worker.clock.wait()[0])
    assert np.allclose(worker.daq.box.pose, before, atol=2e-6)


def test_a_row_beyond_the_limits_is_refused_before_anything_moves(worker):
    for _ in range(200):
        worker._tick(worker.clock.wait()[0])
    before = worker.daq.box.pose.copy()
    rows = [{"target": [1e-4 * k, 0, 0, 0, 0, 0]} for k in range(1, 5)] + [{"target": [0.3, 0, 0, 0, 0, 0]}]
    with pytest.raises(LimitViolation):
        worker._playlist({"targets": rows, "continuous": {"interval_s": 60.0}})
    assert worker.plan is None and worker.runner.activity is None
    assert np.allclose(worker.daq.box.pose, before, atol=2e-6)


def test_a_cancel_ends_a_continuous_playlist_and_the_box_holds(worker):
    worker._playlist({"targets": _sine_rows(), "continuous": {"interval_s": INTERVAL_S}})
    for _ in range(500):
        worker._tick(worker.clock.wait()[0])
    worker._cancel({"reason": "test"})
    for _ in range(5):
        worker._tick(worker.clock.wait()[0])
    assert worker.plan is None and worker.runner.activity is None
    for _ in range(200):
        worker._tick(worker.clock.wait()[0])
    held = worker.daq.box.pose.copy()
    for _ in range(200):
        worker._tick(worker.clock.wait()[0])
    assert np.abs(worker.daq.box.pose - held).max() < 5e-6


# ---- a path fed one target at a time (a hybrid run's coordinator) ---------------------------------
def test_a_path_fed_target_by_target_reports_each_sample_and_ends_holding_at_its_last(worker):
    from control_worker.worker.errors import CommandError
    with pytest.raises(CommandError, match="no continuous path"):
        worker._continuous_target({"target": [0.0] * 6})
    assert worker._continuous({"interval_s": INTERVAL_S})["started"] == "continuous"
    rows = [row["target"] for row in _sine_rows(rows=40)]
    worker._continuous_target({"target": rows[0]})
    with pytest.raises(ValueError, match="already posted"):
        worker._continuous_target({"target": rows[1]})
    seen, posted = 0, 1
    for _ in range(5000):
        worker._tick(worker.clock.wait()[0])
        answer = worker._continuous_samples({"after": seen})
        for sample in answer["samples"]:
            seen = sample["index"]
            assert sample["target"] == pytest.approx(rows[seen - 1])
            if posted < len(rows):
                worker._continuous_target({"target": rows[posted]})
                posted += 1
            elif answer["running"]:
                worker._continuous_end({})
        if worker.plan is None:
            break
    assert seen == len(rows) and worker.runner.activity is None
    assert worker._continuous_samples({"after": 0})["done"]
    with pytest.raises(CommandError, match="no continuous path runs"):
        worker._continuous_target({"target": rows[0]})
    assert len(_journal(worker)) == len(rows)


def test_a_streamed_target_beyond_the_limits_is_refused_and_a_late_one_holds_the_box(worker):
    worker._continuous({"interval_s": INTERVAL_S, "trajectory": {"max_wait_s": 0.3}})
    with pytest.raises(LimitViolation):
        worker._continuous_target({"target": [0.3, 0, 0, 0, 0, 0]})
    worker._continuous_target({"target": [1e-4, 0, 0, 0, 0, 0]})
    for _ in range(2000):                   # nothing more is posted: the path waits, then holds
        worker._tick(worker.clock.wait()[0])
        if worker.plan is None:
            break
    assert worker.plan is None and worker.runner.activity is None
    # it extrapolated past 0.1 mm by at most 1.5 times the last increment's pace over its
    # interval and half an interval more (0.225 mm), then held
    assert abs(worker.daq.box.pose[0]) < 1e-4 + 0.225e-3 + 2e-5


def test_a_target_posted_after_an_estop_is_refused_by_the_authority(worker):
    """The e-stop wins over a target that arrives with or after it: the authority refuses it
    (and says why), whether or not the path has been torn down yet."""
    from control_worker.worker.errors import CommandError
    worker._continuous({"interval_s": INTERVAL_S})
    worker._continuous_target({"target": [1e-4, 0, 0, 0, 0, 0]})
    for _ in range(20):
        worker._tick(worker.clock.wait()[0])
    worker._on_estop(None)                              # on the reading thread, before the next tick
    with pytest.raises(CommandError) as refused:
        worker._continuous_target({"target": [2e-4, 0, 0, 0, 0, 0]})
    assert "no continuous path" not in str(refused.value)
    assert worker.continuous_test.posted == 1           # nothing was posted
