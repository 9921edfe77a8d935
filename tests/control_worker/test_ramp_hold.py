"""Ramp-hold with and without the digital integrator (report §5.2, Figs. 5.3 vs 5.7).

The welded aluminium column under lateral ramp-hold steps: the vertical
actuators carry the column's end moment, so with the proportional loop alone
their force-dependent residual errors leave an x error and a θy drift; the
digital integrator drives every stroke into its tolerance before each hold.

With the integrator a result's ``converged`` is True by construction (a step
that does not converge raises :class:`ConvergenceTimeout`), so what a step
reached is checked on the plant's truth: the true strokes and the platform's
true pose at the end of each hold; and a seized actuator shows both ways of
not converging (a timeout with the integrator, ``converged`` False without).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.control.ramp_hold import (DEFAULT_TOLERANCE_M, ConvergenceTimeout, Phase,
                                              RampHoldSettings, RampHoldStep)
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

TOL = np.array(DEFAULT_TOLERANCE_M)
STEPS_MM = (0.5, 1.0, 2.0, -1.0)


def _welded_column(integrator: bool, specimen: str = "linear-beam-column", **settings):
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5, integrator=integrator, **settings)
    return start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind=specimen)), settings)


def _run(integrator: bool):
    runner = _welded_column(integrator)
    return [runner.run_step([x * 1e-3, 0, 0, 0, 0, 0]) for x in STEPS_MM]


@pytest.fixture(scope="module")
def with_integrator_truth():
    """The integrator's steps with, at the end of each hold, the true strokes (no LVDT noise)
    and the platform's true pose."""
    runner = _welded_column(integrator=True)
    box = runner.daq.box
    out = []
    for x in STEPS_MM:
        result = runner.run_step([x * 1e-3, 0, 0, 0, 0, 0])
        out.append((result, np.array(box.actuators.strokes), box.pose.copy()))
    return out


@pytest.fixture(scope="module")
def proportional_only():
    return _run(integrator=False)


@pytest.fixture(scope="module")
def with_integrator():
    return _run(integrator=True)


def test_proportional_loop_leaves_errors_well_above_tolerance(proportional_only):
    # Fig. 5.3: the lateral error and the θy drift grow with the reaction force.
    x_errors = np.array([abs(r.error[0]) for r in proportional_only])
    ry_errors = np.array([abs(r.error[4]) for r in proportional_only])
    assert x_errors.max() > 5 * TOL[0]                  # > 0.1 mm
    assert ry_errors.max() > math.radians(0.02)        # the report's θy drift is visible
    stroke_errors = np.array([np.abs(r.target_strokes - r.strokes) for r in proportional_only])
    # Z actuators, which carry the moment, end far outside their 0.01 mm tolerance.
    assert (stroke_errors[:, 3:] > 3 * TOL[3:]).any(axis=1).all()
    assert not any(r.converged for r in proportional_only)
    # Errors grow with the lateral load: step 3 (2 mm) vs step 1 (0.5 mm).
    assert x_errors[2] > 2 * x_errors[0]


def test_digital_integrator_brings_every_actuator_within_tolerance(with_integrator):
    # Fig. 5.7: every step converged (Eq. 5.3 held for all six) before its hold.
    assert all(r.converged and r.iterations > 0 for r in with_integrator)
    for r in with_integrator:
        # Hold-averaged strokes: within tolerance, with 20 % for the 1.5 µm LVDT
        # noise and the last ticks of settling after the integrator stops.
        assert np.all(np.abs(r.target_strokes - r.strokes) <= 1.2 * TOL), r.step


def test_the_true_strokes_and_pose_reach_the_target(with_integrator_truth):
    # Seen: true strokes within 1.02 of their tolerance (Z1, the LVDT noise it converged on),
    # the true pose within 7.2 µm of the target and θy within 0.057 mrad.
    for result, strokes, pose in with_integrator_truth:
        assert np.all(np.abs(strokes - result.target_strokes) <= 1.2 * TOL), result.step
        error = pose - result.target
        assert np.all(np.abs(error[:3]) <= TOL[0]), result.step
        assert np.all(np.abs(error[3:]) <= math.radians(0.005)), result.step


def test_a_seized_actuator_does_not_converge():
    # Z2 seized, no specimen, 1 mm down (+z: every Z actuator extends 1 mm): with the
    # integrator the strokes never reach tolerance and the step fails, holding its last
    # command; without it the step ends and says it did not converge.
    down = [0, 0, 1e-3, 0, 0, 0]
    runner = _welded_column(integrator=True, specimen="none", convergence_timeout_s=2.0)
    runner.daq.box.stall_actuator(4)
    with pytest.raises(ConvergenceTimeout):
        runner.run_step(down)
    held = list(runner.command)
    runner.hold(100)
    assert runner.command == held
    runner = _welded_column(integrator=False, specimen="none")
    runner.daq.box.stall_actuator(4)
    result = runner.run_step(down)
    assert not result.converged
    assert abs(result.target_strokes[4] - result.strokes[4]) > 0.5e-3


def test_integrator_improves_cartesian_accuracy(proportional_only, with_integrator):
    p_x = max(abs(r.error[0]) for r in proportional_only)
    i_x = max(abs(r.error[0]) for r in with_integrator)
    p_ry = max(abs(r.error[4]) for r in proportional_only)
    i_ry = max(abs(r.error[4]) for r in with_integrator)
    assert i_x < p_x / 5 and i_x < TOL[0]
    assert i_ry < p_ry / 5


def test_loads_follow_the_column_stiffness(with_integrator):
    # Linear elastic column: Fx proportional to x (within load-cell noise).
    fx = np.array([r.loads[0] for r in with_integrator])
    x = np.array([r.measured[0] for r in with_integrator])
    k = fx / x
    assert np.all(k > 0) and k.max() / k.min() < 1.05


def test_half_sine_ramp_follows_eq_5_1():
    settings = RampHoldSettings(ramp_time_s=2.0, hold_time_s=0.0)
    step = RampHoldStep([0.0] * 6, [0.002] * 6, [1e-5] * 6, settings, start_time_s=10.0)
    zeros = [0.0] * 6
    for t, expected in ((10.0, 0.0), (10.5, 0.001 - 0.001 * math.cos(math.pi / 4)),
                        (11.0, 0.001), (11.5, 0.001 + 0.001 * math.sin(math.pi / 4))):
        command = step.update(t, zeros, zeros)
        assert command == pytest.approx([expected + 1e-5] * 6, abs=1e-15)
    assert step.phase is Phase.RAMP


def test_integrator_update_follows_eq_5_4():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=1.0, integrator_gain_per_s=4.0,
                                settle_window=1)
    step = RampHoldStep([0.0] * 6, [0.001] * 6, [0.0] * 6, settings, start_time_s=0.0)
    zeros = [0.0] * 6
    step.update(1.0, zeros, zeros)                     # end of ramp -> convergence
    measured = [0.0009] * 6                            # 0.1 mm short everywhere
    command = step.update(1.001, measured, zeros)
    # δl^i = 0 + G_I·(δl^t − δl^m)·Δt = 4 · 1e-4 · 1e-3, command = δl^t + δl^i (Eq. 5.5)
    assert command == pytest.approx([0.001 + 4e-7] * 6, rel=1e-9)
    step.update(1.002, [0.001] * 6, zeros)              # within tolerance -> hold
    assert step.phase is Phase.HOLD and step.converged


def _converging(settings, capacity=None):
    step = RampHoldStep([0.0] * 6, [0.001] * 6, [0.0] * 6, settings, start_time_s=0.0,
                        force_capacity_n=capacity)
    zeros = [0.0] * 6
    step.update(1.0, zeros, zeros)                     # end of ramp -> convergence
    return step


def test_integrator_correction_is_clamped():
    settings = RampHoldSettings(ramp_time_s=1.0, integrator_gain_per_s=50.0, integrator_limit_m=1e-4,
                                convergence_timeout_s=100.0)
    step = _converging(settings)
    short = [0.0005] * 6                                # 0.5 mm short, valve not saturated
    for k in range(1, 1001):
        step.update(1.0 + k * 1e-3, short, [0.0] * 6)
    # Unclamped: 50 /s · 0.5 mm · 1 s = 25 mm (the saturation test alone would stop it at 0.5 mm).
    assert step.integrator == pytest.approx([1e-4] * 6, rel=1e-12)


@pytest.mark.parametrize("strokes, forces", [
    ([-0.0005] * 6, [0.0] * 6),                         # 1.5 mm of servo error: valve saturated
    ([0.0009] * 6, [0.0] * 5 + [-0.97 * 4448.0]),       # Z3 at 97 % of its capacity
])
def test_integrator_holds_while_a_valve_is_saturated_or_a_force_is_near_capacity(strokes, forces):
    settings = RampHoldSettings(ramp_time_s=1.0, convergence_timeout_s=100.0)
    step = _converging(settings, capacity=[4448.0] * 6)
    iterations = step.iterations
    for k in range(1, 101):
        command = step.update(1.0 + k * 1e-3, strokes, forces)
    assert step.integrator == [0.0] * 6 and command == [0.001] * 6
    assert step.windup_ticks == 100 and step.iterations == iterations
    step.update(1.101, [0.0009] * 6, [0.0] * 6)         # back in range: integrates again
    assert all(i > 0 for i in step.integrator) and step.iterations == iterations + 1
