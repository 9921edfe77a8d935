"""The worker's loop in this process, tick by tick, on the virtual clock.

What a command sees at the start of a tick (``status`` is answered before the
tick's control work) must agree with what the worker will accept: a plan with
several requests (a mixed-mode step's ramps, a playlist's steps) never shows
"idle" between two of them.
"""

from __future__ import annotations

import uuid

import pytest

from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import Worker

SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}


@pytest.fixture
def worker(tmp_path):
    tag = uuid.uuid4().hex[:8]
    w = Worker(WorkerConfig(heartbeat_timeout_s=0), str(tmp_path / "w.sock"), f"lbcb-test-{tag}",
               tmp_path / "journal", clock="virtual")
    w.runner.auto_balance()
    w.runner.set_pressure("low")
    w.runner.set_pressure("high")
    yield w
    w.close()


def _run_plan(worker: Worker, max_ticks: int = 60_000) -> list[str]:
    """Tick until the plan ends; the phase a request would see before each tick."""
    seen = []
    for _ in range(max_ticks):
        if worker.plan is None:
            return seen
        phase = worker._status({})["phase"]
        seen.append(phase)
        assert phase != "idle", f"idle while the {worker.plan_name} plan runs, after {len(seen)} ticks"
        worker._tick(worker.clock.wait()[0])
    raise AssertionError("the plan did not end")


def test_a_mixed_step_is_never_idle_between_its_ramps(worker):
    worker._step({"target": [0.001, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"], "settings": SHORT})
    seen = _run_plan(worker)
    assert {"mixed-iteration"} <= set(seen)
    assert worker._status({})["phase"] == "idle"
    # and idle means free: the next step is accepted at once
    assert worker._step({"target": [0.0, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"],
                         "settings": SHORT})["started"] == "mixed"


def test_a_playlist_is_never_idle_between_its_steps(worker):
    worker._playlist({"targets": [{"target": [x, 0, 0, 0, 0, 0]} for x in (0.0005, 0.0)]})
    seen = _run_plan(worker)
    assert {"ramp", "hold"} <= set(seen)
    assert worker.runner.step_count == 2
    assert worker._status({})["phase"] == "idle"
