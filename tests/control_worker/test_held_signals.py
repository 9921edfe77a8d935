"""What the worker publishes and journals for a step's end, on an in-process worker (virtual
clock): the recorded step's hold-averaged pose and loads and the time it was recorded, in the
snapshot of the very tick it ended in; a cancel that says who and why, in the log and the
``abort`` event; and a step a cancel ended mid-way journaled as one that did not converge."""

from __future__ import annotations

import logging
import time

import pytest
from pydantic import ValidationError
from worker_harness import run_ticks, virtual_worker

from control_worker.worker.channel import Request
from control_worker.worker.config import WorkerConfig
from control_worker.worker.shared_state import SharedStateReader

SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}
SLOW = {"ramp_time_s": 2.0, "hold_time_s": 0.2}
TARGET = [5e-4, 0.0, 0.0, 0.0, 0.0, 0.0]


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path, WorkerConfig(heartbeat_timeout_s=0))
    yield w
    w.close()


@pytest.fixture
def reader(worker):
    r = SharedStateReader.attach(worker.shm.name)
    yield r
    r.close()


def _journaled(worker, count: int) -> list[dict]:
    """The journal's records once ``count`` are written: after a tick (a step ended outside
    one is handed to the journal at the next), by the journal's thread, in its time."""
    run_ticks(worker, 1)
    deadline = time.monotonic() + 30.0
    while worker.journal.last_seq < count:
        assert time.monotonic() < deadline, f"{count} records were not journaled in 30 s"
        time.sleep(0.01)
    return [entry["record"] for entry in worker.journal.unacknowledged()]


def _until_idle(worker) -> None:
    for _ in range(60_000):
        if worker.plan is None:
            return
        run_ticks(worker, 1)
    raise AssertionError("the plan did not end")


def test_the_tick_a_step_ends_in_publishes_its_hold_averages_and_when(worker, reader):
    started = worker._step({"target": TARGET, "settings": SHORT})
    _until_idle(worker)
    snapshot = reader.snapshot()                       # the tick the step ended and was recorded in
    [record] = _journaled(worker, 1)
    assert snapshot["held_time"][0] == record["time"] > started["time"]
    assert snapshot["held_displacement"][0].tolist() == record["measured"]
    assert snapshot["held_load"][0].tolist() == record["loads"] and snapshot["held_averaged"][0] == 1
    assert snapshot["measured_displacement"][0].tolist() != record["measured"]     # one tick's reading


def test_a_step_ended_early_publishes_where_it_held_as_no_average(worker, reader):
    worker._step({"target": TARGET, "settings": SLOW})
    run_ticks(worker, 400)
    worker._cancel({"by": "the operator"})
    run_ticks(worker, 1)
    snapshot = reader.snapshot()
    [record] = _journaled(worker, 1)
    assert snapshot["held_displacement"][0].tolist() == record["measured"] and snapshot["held_averaged"][0] == 0
    assert snapshot["held_load"][0].tolist() == record["loads"]


def test_a_cancel_says_who_and_why_in_the_log_and_the_abort_event(worker, caplog):
    broadcast = []
    worker.channel.broadcast = lambda event, data: broadcast.append((event, data))
    worker._step({"target": TARGET, "settings": SLOW})
    run_ticks(worker, 50)
    with caplog.at_level(logging.WARNING, logger="control_worker.worker.service"):
        worker._cancel({"by": "remote session coordinator", "reason": "client gone mid-step"})
    assert "holding: cancelled by remote session coordinator: client gone mid-step" in caplog.text
    assert broadcast == [("abort", {"reason": "cancelled by remote session coordinator: client gone mid-step",
                                    "fault": ""})]
    worker._step({"target": TARGET, "settings": SLOW})
    run_ticks(worker, 50)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="control_worker.worker.service"):
        worker._cancel({})
    assert "holding: cancelled by the operator" in caplog.text


@pytest.mark.parametrize("params", [{"by": "remote\nsession"}, {"reason": "gone\x1b[2J"}, {"by": ""},
                                    {"by": "x" * 161}, {"reason": "y" * 257}, {"who": "me"}])
def test_a_cancel_with_a_bad_who_or_why_is_refused_and_the_step_runs_on(worker, params):
    worker._step({"target": TARGET, "settings": SLOW})
    run_ticks(worker, 50)
    with pytest.raises(ValidationError):
        worker._cancel(params)
    assert worker.plan_name == "step" and worker.runner.activity is not None
    replies = []
    worker.channel.reply = lambda request, result=None, error=None: replies.append(error)
    worker._handle(Request(id=1, method="cancel", params=params, client=None))      # as the channel hands it
    assert replies[0].code == "invalid-params" and worker.runner.activity is not None


def test_a_step_a_cancel_ends_mid_way_is_journaled_as_not_converged_with_why(worker):
    started = worker._step({"target": TARGET, "settings": SLOW})
    run_ticks(worker, 400)
    held, held_at = list(map(float, worker.runner.measured[2])), worker.runner.time_s    # when it ended
    worker._cancel({"by": "remote session coordinator", "reason": "client gone mid-step"})
    [record] = _journaled(worker, 1)
    assert record["kind"] == "step" and record["converged"] is False
    assert record["ended_early"] == "cancelled by remote session coordinator: client gone mid-step"
    assert record["plan"] == "step" and record["target"] == TARGET
    assert record["measured"] == held and 0 < record["measured"][0] < TARGET[0]       # held part way
    assert record["commands"] == list(worker.runner.command)
    assert record["duration_s"] == held_at - started["time"] > 0
    worker._step({"target": TARGET, "settings": SHORT})                              # the box moves on
    _until_idle(worker)
    first, second = _journaled(worker, 2)
    assert second["converged"] and "ended_early" not in second and second["step"] == first["step"]


def test_a_cancel_with_nothing_moving_journals_nothing(worker):
    worker._cancel({"by": "the operator"})
    run_ticks(worker, 20)
    assert worker.journal.last_seq == 0
