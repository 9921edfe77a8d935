"""Where the worker's mixed mode gets its first stiffness: measured
(``measure_stiffness``), else entered in the configuration, else a mixed step is refused."""

from __future__ import annotations

import time

import numpy as np
import pytest

from control_worker.limits import LimitViolation
from control_worker.simulation.specimens import make_specimen
from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import CommandError
from control_worker.worker.shared_state import SharedStateReader
from worker_harness import run_ticks, virtual_worker

SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}
MIXED = {"target": [0.0005, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"], "settings": SHORT}
PIER = make_specimen("rc-pier").elastic_stiffness()          # the default box's specimen


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path)
    yield w
    w.close()


def _run_plan(worker, max_ticks: int = 400_000) -> None:
    for _ in range(max_ticks):
        if worker.plan is None:
            return
        run_ticks(worker, 1)
    raise AssertionError("the plan did not end")


def _journaled(worker, count: int) -> list[dict]:
    deadline = time.monotonic() + 10.0
    while worker.journal.last_seq < count:
        assert time.monotonic() < deadline, "the journal thread did not write"
        time.sleep(0.01)
    return [entry["record"] for entry in worker.journal.unacknowledged()]


def test_a_mixed_step_without_a_stiffness_is_refused_and_nothing_moves(worker):
    command, time_s = list(worker.runner.command), worker.runner.time_s
    with pytest.raises(CommandError) as refused:
        worker._step(MIXED)
    assert refused.value.code == "no-stiffness"
    assert "measure_stiffness" in str(refused.value) and "mixed_mode.initial_stiffness" in str(refused.value)
    with pytest.raises(CommandError, match="initial stiffness"):
        worker._playlist({"targets": [{"target": [0.0005, 0, 0, 0, 0, 0]},
                                      {"target": MIXED["target"], "load_axes": ["z"]}]})
    assert worker.plan is None and worker.runner.activity is None
    assert list(worker.runner.command) == command and worker.runner.time_s == time_s
    assert worker._status({})["initial_stiffness"] == "none"


def test_the_measured_stiffness_is_journaled_kept_and_mixed_mode_starts_from_it(worker):
    reader = SharedStateReader.attach(worker.shm.name)
    try:
        assert worker._measure_stiffness({})["started"] == "measure_stiffness"
        _run_plan(worker)
        run_ticks(worker, 1)
        published = np.asarray(reader.snapshot()["stiffness"]).reshape(-1)[:36].reshape(6, 6)
    finally:
        reader.close()
    (record,) = _journaled(worker, 1)
    assert record["kind"] == "stiffness-probe" and record["usable"] and np.shape(record["kinematic_jacobian"]) == (6, 6)
    status = worker._stiffness_status({})
    assert status["source"] == "measured" and status["measurement"]["stiffness"] == status["stiffness"]
    measured = np.array(status["stiffness"])
    np.testing.assert_allclose(np.diag(measured) / np.diag(PIER), 1.0, atol=0.10)
    np.testing.assert_array_equal(published, measured)         # what a remote coordinator is given
    worker._step(MIXED)
    assert worker.mixed is not None
    np.testing.assert_array_equal(worker.mixed._initial_diagonal, np.diag(measured))
    _run_plan(worker)
    mixed = _journaled(worker, 2)[-1]
    assert mixed["kind"] == "mixed-step" and mixed["converged"]
    assert abs(mixed["load_error"][2]) <= worker.config.mixed_mode.load_tolerance[2]


def test_a_configured_stiffness_serves_until_one_is_measured(tmp_path):
    entered = np.diag([5e6, 5e6, 2e7, 2e5, 2e5, 4e4])
    config = WorkerConfig(heartbeat_timeout_s=0, mixed_mode={"initial_stiffness": entered.tolist()})
    worker = virtual_worker(tmp_path, config)
    try:
        assert worker._status({})["initial_stiffness"] == "configured"
        np.testing.assert_array_equal(worker._mixed().stiffness, entered)
        worker._measure_stiffness({})
        _run_plan(worker)
        assert worker.mixed is None and worker._status({})["initial_stiffness"] == "measured"
        assert not np.array_equal(worker._mixed().stiffness, entered)
    finally:
        worker.close()


def test_a_probe_beyond_the_limits_is_refused_before_anything_moves(worker):
    command, time_s = list(worker.runner.command), worker.runner.time_s
    beyond = [0.03, 1e-4, 1e-4, 0.01, 0.01, 0.01]           # x band ±25.4 mm on the default box
    with pytest.raises(LimitViolation, match="cartesian-displacement"):
        worker._measure_stiffness({"amplitude": beyond})
    assert worker.plan is None and worker.runner.activity is None and not worker.runner.limits.latched
    assert list(worker.runner.command) == command and worker.runner.time_s == time_s
    with pytest.raises(ValueError):
        worker._measure_stiffness({"amplitude": [0.0] * 6})


@pytest.mark.parametrize("matrix, message", [
    (np.eye(5), "6x6"), (np.diag([1e6] * 5 + [0.0]), "positive diagonal"),
    (np.full((6, 6), np.nan), "finite"),
])
def test_a_configured_stiffness_is_validated(matrix, message):
    with pytest.raises(ValueError, match=message):
        WorkerConfig.model_validate({"mixed_mode": {"initial_stiffness": matrix.tolist()}})


def test_the_old_top_level_initial_stiffness_is_read_into_mixed_mode():
    entered = (np.eye(6) * 1e6).tolist()
    config = WorkerConfig.model_validate({"initial_stiffness": entered, "mixed_mode": {"max_iterations": 5}})
    assert config.mixed_mode.initial_stiffness == entered and config.mixed_mode.max_iterations == 5
    np.testing.assert_array_equal(config.starting_stiffness(), entered)
    assert WorkerConfig().starting_stiffness() is None         # never the specimen's model
    with pytest.raises(ValueError, match="give one"):
        WorkerConfig.model_validate({"initial_stiffness": entered, "mixed_mode": {"initial_stiffness": entered}})
