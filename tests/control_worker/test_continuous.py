"""Continuous testing on one box: the path, the delay, the load loop, the safeguards.

The path's geometry is checked on its own (``PredictorCorrector``); everything else
on the simulated box, its truth read from the plant (``runner.daq.box``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.hybrid.simulated_site import HYBRID_RAMP_HOLD
from control_worker.control.continuous import (ContinuousSettings, ContinuousTest, DelayEstimator,
                                               PredictorCorrector, TrajectoryFault)
from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import MixedModeSettings, SpecimenYielding
from control_worker.limits import LimitViolation
from control_worker.scenarios import measure_stiffness, start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

DISPLACEMENT = ["displacement"] * 6


# ---- the path ------------------------------------------------------------------------------------
def _walk(path: PredictorCorrector, targets, late_ticks: int = 0, max_ticks: int = 100_000):
    """Tick ``path`` through ``targets``, each posted ``late_ticks`` after the last was reached;
    the path's values tick by tick and the ticks the targets were reached at."""
    values, reached, k, waiting = [], [], 0, late_ticks
    pending = list(targets)
    path.post(pending.pop(0))
    while k < max_ticks:
        k += 1
        over = path.advance()
        if over is not None:
            reached.append(k - over)
            waiting = late_ticks
        if not path.known and pending:
            if waiting <= 0:
                path.post(pending.pop(0))
            waiting -= 1
        values.append(float(path.value(path.phase)[0]))
        if not pending and not path.known:
            break
    return np.array(values), reached


def test_on_time_targets_are_passed_through_at_their_instants():
    settings = ContinuousSettings()
    path = PredictorCorrector([0.0], 10.0, settings)
    targets = [[math.sin(0.3 * k)] for k in range(1, 30)]
    values, reached = _walk(path, targets)
    assert reached == pytest.approx([10.0 * k for k in range(1, 30)], abs=1e-9)
    # at each instant the path is at its target (ticks fall on the instants here)
    assert values[np.array(reached[:-1], dtype=int) - 1] == pytest.approx([t[0] for t in targets[:-1]], abs=1e-9)
    assert path.late_ticks == 0


def test_a_late_target_slows_the_path_it_never_jumps_and_still_gets_reached():
    settings = ContinuousSettings()
    on_time, _ = _walk(PredictorCorrector([0.0], 20.0, settings), [[0.01 * k] for k in range(1, 8)])
    path = PredictorCorrector([0.0], 20.0, settings)
    late, reached = _walk(path, [[0.01 * k] for k in range(1, 8)], late_ticks=19)
    assert path.late_ticks > 0
    # a ramp at 0.01 per 20 ticks: steps of 0.0005 a tick on time (1.5 times that at the end of
    # the first interval, the quadratic from rest through the first target); late, the path catches up
    # after the target came (faster, over min_correction of an interval) but never jumps: the
    # blend starts where the extrapolation had got to (a jump would be the ~0.005 it had lost)
    assert np.max(np.abs(np.diff(on_time))) <= 0.0005 * 1.5 * 1.01
    assert np.max(np.abs(np.diff(late))) <= 0.0005 * 4
    # every target reached, each later than on time but at least min_correction after it came
    assert len(reached) == 7 and reached[-1] > 7 * 20
    assert late[-1] == pytest.approx(0.07)


def test_a_path_with_no_next_target_stops_extrapolating_past_max_overrun():
    settings = ContinuousSettings(max_overrun=0.5)
    path = PredictorCorrector([0.0], 10.0, settings)
    path.post([1.0])
    while path.advance() is None:
        pass
    for _ in range(10_000):
        path.advance()
    assert path.phase == pytest.approx(1.5)
    assert path.speed == pytest.approx(settings.min_speed)


def test_a_path_left_without_targets_goes_no_further_than_the_last_increments_pace():
    """From rest, a step: the quadratic through (0, 0, 1) would reach 4.4 at 1.5 intervals."""
    settings = ContinuousSettings(max_overrun=0.5)
    path = PredictorCorrector([0.0], 10.0, settings)
    path.post([1.0])
    while path.advance() is None:
        pass
    furthest = 1.0
    for _ in range(1000):
        path.advance()
        furthest = max(furthest, float(path.value(path.phase)[0]))
    assert furthest == pytest.approx(1.0 + 1.5 * 1.5, abs=1e-9)


def test_the_delay_estimator_finds_a_lag_beside_an_offset_and_a_gain():
    period, tau = 0.001, 0.023
    estimator = DelayEstimator(period, 2.0, [1e-3])
    for k in range(5000):
        t = k * period
        reference = 2e-3 * math.sin(2 * math.pi * 0.7 * t)
        lagged = 0.9 * 2e-3 * math.sin(2 * math.pi * 0.7 * (t - tau)) + 5e-5
        estimator.add([reference], [lagged])
    assert estimator.delay_s == pytest.approx(tau * 0.9, rel=0.05)


# ---- on the simulated box ---------------------------------------------------------------------------
def _box(specimen: str = "linear-beam-column", seed: int = 0):
    runner = start_box(SimulatedBoxConfig(preset="fifth-scale-left", specimen=SpecimenModel(kind=specimen),
                                          seed=seed), HYBRID_RAMP_HOLD)
    return runner, measure_stiffness(runner).stiffness


def _drive(runner, test: ContinuousTest, targets):
    """Post ``targets`` as they are reached; the samples."""
    base = np.array(runner.target_pose)
    samples, pending = [], [base + t for t in targets]
    test.post_target(pending.pop(0))
    runner.start_trajectory(test)
    while runner.activity is not None:
        runner.tick()
        runner.time_s = runner.daq.tick()
        sample = test.take_sample()
        if sample is not None:
            samples.append(sample)
            if pending:
                test.post_target(pending.pop(0))
            else:
                test.finish()
    return samples


def _sine(amplitude_m: float, frequency_hz: float, steps: int, dt_s: float = 0.01, axis: int = 0):
    out = []
    for k in range(1, steps + 1):
        target = np.zeros(6)
        target[axis] = amplitude_m * math.sin(2 * math.pi * frequency_hz * k * dt_s)
        out.append(target)
    return out


@pytest.fixture(scope="module")
def column():
    return _box()


def test_delay_compensation_halves_the_tracking_error_at_real_time(column):
    _, stiffness = column
    errors, delays = {}, {}
    for compensated in (False, True):
        runner, _ = _box()
        settings = ContinuousSettings(time_scale=1.0, delay_compensation=compensated)
        test = ContinuousTest(runner, stiffness, DISPLACEMENT, 10.0, settings)
        samples = _drive(runner, test, _sine(2e-3, 2.0, 250))
        error = np.array([s.tracking_error[0] for s in samples[50:]])
        errors[compensated] = float(np.sqrt(np.mean(error ** 2)))
        delays[compensated] = test.delay_s
    # the servo's lag: the proportional loop at 40 1/s (25 ms) and the tick that carries the command
    assert 0.015 < delays[False] < 0.03 and delays[True] == pytest.approx(delays[False], abs=0.003)
    assert errors[True] < 0.6 * errors[False]


def test_the_path_ends_holding_at_its_last_target_and_the_truth_is_there(column):
    runner, stiffness = _box()
    test = ContinuousTest(runner, stiffness, DISPLACEMENT, 50.0, ContinuousSettings(time_scale=5.0))
    targets = _sine(1e-3, 0.5, 60)
    targets[-1] = np.array([1e-3, 0, 0, 0, 0, 0])
    _drive(runner, test, targets)
    base = np.array(test.path.last_target)
    for _ in range(500):                            # held: the integrator works off what is left
        runner.tick()
        runner.time_s = runner.daq.tick()
    truth = runner.daq.box.pose
    assert runner.activity is None and runner.phase == "idle"
    assert truth[0] - base[0] == pytest.approx(0.0, abs=2e-5)


def test_a_target_beyond_the_limits_is_refused_before_the_box_heads_for_it(column):
    runner, stiffness = _box()
    test = ContinuousTest(runner, stiffness, DISPLACEMENT, 10.0, ContinuousSettings(time_scale=1.0))
    before = runner.daq.box.pose.copy()
    far = np.array(runner.target_pose) + np.array([0.2, 0, 0, 0, 0, 0])     # far outside the band
    with pytest.raises(LimitViolation):
        test.post_target(far)
    assert test.posted == 0 and runner.activity is None
    assert np.allclose(runner.daq.box.pose, before, atol=1e-9)


def _assert_holds(runner) -> None:
    """The activity ended and the box comes to rest near where it was: the hold drops what the
    integrator had added (``StepRunner._hold_measured``), so the column's load takes the
    servo's compliance back (tens of microns here), then nothing moves."""
    assert runner.activity is None
    held = runner.daq.box.pose.copy()
    poses = []
    for _ in range(400):
        runner.tick()
        runner.time_s = runner.daq.tick()
        poses.append(runner.daq.box.pose.copy())
    assert np.abs(poses[-1][:3] - held[:3]).max() < 2e-4
    assert np.abs(poses[-1] - poses[199]).max() < 5e-6


def test_a_coordinator_that_stops_sending_targets_holds_the_box(column):
    runner, stiffness = _box()
    settings = ContinuousSettings(time_scale=1.0, max_wait_s=0.3)
    test = ContinuousTest(runner, stiffness, DISPLACEMENT, 10.0, settings)
    test.post_target(np.array(runner.target_pose) + np.array([1e-4, 0, 0, 0, 0, 0]))
    runner.start_trajectory(test)
    with pytest.raises(TrajectoryFault, match="no next target"):
        for _ in range(5000):
            runner.tick()
            runner.time_s = runner.daq.tick()
    _assert_holds(runner)


def test_a_sensor_fault_in_a_continuous_test_holds_the_box(column):
    runner, stiffness = _box()
    test = ContinuousTest(runner, stiffness, DISPLACEMENT, 10.0, ContinuousSettings(time_scale=1.0))
    targets = [np.array(runner.target_pose) + t for t in _sine(1e-3, 1.0, 200)]
    test.post_target(targets.pop(0))
    runner.start_trajectory(test)
    with pytest.raises(StepFault):
        for k in range(3000):
            if k == 400:
                runner.daq.box.inject_sensor_fault("nan", 2)
            runner.tick()
            runner.time_s = runner.daq.tick()
            if test.take_sample() is not None and targets:
                test.post_target(targets.pop(0))
    _assert_holds(runner)


@pytest.fixture(scope="module")
def pier():
    return _box("rc-pier")


def test_the_load_loop_holds_the_axial_load_while_the_pier_drifts(pier):
    runner, stiffness = pier
    runner, _ = _box("rc-pier")
    modes = ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    axial = 4_000.0
    test = ContinuousTest(runner, stiffness, modes, 100.0, ContinuousSettings(time_scale=10.0))
    targets = _sine(5e-4, 0.5, 300)
    for t in targets:
        t[2] = axial
    # the axial load is put on by the loop from zero: judge it once there
    samples = _drive(runner, test, [np.r_[0, 0, axial, 0, 0, 0]] * 20 + targets)
    base = np.array(runner.target_pose)
    errors = [abs(s.loads[2] - axial) / axial for s in samples[30:]]
    assert max(errors) < 0.01
    drift = [abs(s.measured[0] - s.target[0]) for s in samples[30:]]
    assert max(drift) < 3e-5 and base is not None


def test_a_load_that_cannot_be_held_holds_the_box_before_it_runs_away(pier):
    _, stiffness = pier
    runner, _ = _box("rc-pier")
    modes = ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    mixed = MixedModeSettings(max_step_displacement=(5e-3, 5e-3, 1e-3, 0.05, 0.05, 0.05))
    # a hundred times the stiffness the loop assumes is a hundredth of its gain... so ask it
    # for a load the pier cannot give at the travel it allows in one interval instead
    test = ContinuousTest(runner, stiffness, modes, 1000.0, ContinuousSettings(time_scale=100.0), mixed)
    start_z = runner.daq.box.pose[2]
    with pytest.raises(SpecimenYielding, match="not held"):
        _drive(runner, test, [np.r_[0, 0, 400_000.0, 0, 0, 0]] * 5)
    assert runner.activity is None
    assert runner.daq.box.pose[2] - start_z < 1.2e-3       # the loop's bound, not the stroke
