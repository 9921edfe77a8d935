"""Holds at the measured strokes, pressure rises that check |command − stroke|, and
per-step settings bounded by the configuration, on an in-process worker (virtual clock).

The aluminium column at low pressure stalls a 1.5 mm x step at ~1.25 mm: the
command used to wind ~1 mm ahead of the pistons, below the old 2.03 mm
following-error bound, and a rise to high pressure (or a cancel, then high) drove
x to 1.83-1.87 mm.
"""

from __future__ import annotations

import numpy as np
import pytest
from worker_harness import run_ticks, virtual_worker

from control_worker.control.ramp_hold import DEFAULT_TOLERANCE_M
from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import CommandError

COLUMN = {"hardware": {"kind": "simulated", "specimen": {"kind": "linear-beam-column"}}, "heartbeat_timeout_s": 0,
          "ramp_hold": {"ramp_time_s": 1.0, "hold_time_s": 0.5, "convergence_timeout_s": 10.0}}


@pytest.fixture
def column(tmp_path):
    worker = virtual_worker(tmp_path, WorkerConfig.model_validate(COLUMN))
    worker._pressure({"state": "low"})
    run_ticks(worker, 500)
    yield worker
    worker.close()


def _x_after_high(worker, ticks: int = 2000) -> float:
    worker._pressure({"state": "high"})
    xs = []
    for _ in range(ticks):
        run_ticks(worker, 1)
        xs.append(worker.runner.measured[2][0])
    return max(xs)


def test_a_stall_at_low_pressure_trips_the_following_error_and_high_pressure_overshoots_nothing(column):
    worker = column
    worker._step({"target": [1.5e-3, 0, 0, 0, 0, 0]})
    events = []
    for _ in range(6000):
        run_ticks(worker, 1)
        events = [e for e in worker.runner.limits.events if e.kind.value == "following-error"]
        if events or worker.plan is None:
            break
    assert events, "the stalled step never tripped the following error"
    assert worker.plan is None and worker.phase == "stopped"
    strokes = np.array(worker.runner.measured[0])
    assert np.abs(np.array(worker.runner.command) - strokes - worker.runner.balance_offset).max() < 1e-12
    worker._fault_reset({})
    assert _x_after_high(worker) <= 1.5e-3 + DEFAULT_TOLERANCE_M[0]


def test_cancel_mid_stall_then_high_pressure_stays_short_of_the_target(column):
    worker = column
    worker._step({"target": [1.5e-3, 0, 0, 0, 0, 0]})
    run_ticks(worker, 1200)                         # ramped, stalling, not yet tripped (0.5 s)
    assert worker.plan is not None
    worker._cancel({})
    x_cancel = worker.runner.measured[2][0]
    assert 0.5e-3 < x_cancel < 1.5e-3
    assert _x_after_high(worker) <= max(x_cancel, 0) + 1e-4, "high pressure drove the box past where it held"


def test_a_pressure_rise_with_the_command_far_from_the_strokes_is_refused(column):
    worker = column
    runner = worker.runner
    runner.balance_offset = np.array([1.2e-3, 0, 0, 0, 0, 0])     # a bad balance: 1.2 mm of servo error
    with pytest.raises(CommandError, match="X1 command is .*from its stroke"):
        worker._pressure({"state": "high"})
    assert worker.daq.pressure.value == "low"


def test_per_step_settings_may_not_loosen_the_configuration(tmp_path):
    worker = virtual_worker(tmp_path)
    try:
        for loose in ({"saturation_error_m": 0.05}, {"convergence_timeout_s": 3600.0},
                      {"integrator_limit_m": 0.01}, {"force_fraction": 1.0}):
            with pytest.raises(ValueError, match="beyond the configuration's ramp_hold"):
                worker._step({"target": [1e-4, 0, 0, 0, 0, 0], "settings": loose})
            assert worker.plan is None and worker.runner.activity is None
        started = worker._step({"target": [1e-4, 0, 0, 0, 0, 0],
                                "settings": {"ramp_time_s": 0.5, "convergence_timeout_s": 5.0}})
        assert started["started"] == "step"
    finally:
        worker.close()


def test_lvdt_gains_are_checked_in_the_units_they_will_read(tmp_path):
    """A box at 23.0 mm on Z strokes: gains of −5 % make the corrected readings
    23.0/0.95 = 24.2 mm, beyond the 24.1 mm band: refused before anything changes."""
    worker = virtual_worker(tmp_path)
    try:
        runner = worker.runner
        geometry = runner.kinematics.geometry
        strokes = [0.0, 0.0, 0.0, 0.023, 0.023, 0.023]
        runner.measured = (strokes, [0.0] * 6, list(runner.kinematics.forward(strokes)), [0.0] * 6)
        config = {"heartbeat_timeout_s": 0, "calibration": {
            "initial_lengths_m": geometry.initial_lengths_m.tolist(), "lvdt_gains": [0, 0, 0, -0.05, -0.05, -0.05]}}
        with pytest.raises(CommandError, match="outside the new limits") as refused:
            worker._load_config({"config": config})
        assert refused.value.code == "limits-violated"
        assert worker.config.calibration is None
    finally:
        worker.close()


def test_a_playlist_with_a_step_the_box_cannot_follow_is_refused_before_motion(tmp_path):
    worker = virtual_worker(tmp_path, WorkerConfig(heartbeat_timeout_s=0, ramp_hold={"ramp_time_s": 0.2}))
    try:
        command = list(worker.runner.command)
        targets = [{"target": [1e-3, 0, 0, 0, 0, 0]}, {"target": [2e-3, 0, 0, 0, 0, 0]},
                   {"target": [9e-3, 0, 0, 0, 0, 0]}]          # 7 mm in 0.2 s: ~55 mm/s peak
        with pytest.raises(ValueError, match="ramp too fast for X"):
            worker._playlist({"targets": targets})
        assert worker.plan is None and list(worker.runner.command) == command
        targets[2] = {"target": [40e-3, 0, 0, 0, 0, 0]}          # beyond the Cartesian band
        with pytest.raises(Exception, match="cartesian-displacement limit on x"):
            worker._playlist({"targets": targets})
        targets[2] = {"target": [3e-3, 0, 0, 0, 0, 0]}
        assert worker._playlist({"targets": targets})["started"] == "playlist"
    finally:
        worker.close()
