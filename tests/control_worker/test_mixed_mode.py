"""Mixed load/displacement control (report §5.3): the three experiments of
§5.3.3 on the simulated box, multi-axis load control, and the Broyden update.

The loads and displacements reached are checked on the plant's truth: what the
simulated specimen carries at the platform's true pose (``SimulatedBox.loads``
and ``.pose``), not the controller's own hold-averaged reading that Eq. 5.18's
exit test already compared with the target. A mixed step that cannot reach
its load ends in a :class:`StepFault`, never in a result: ``converged`` is
True in every result by construction, so the tests below check what a result
holds, and that an unreachable target raises.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest

from control_worker import scenarios
from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import (ControlMode, MixedModeController,
                                               MixedModeNotConverged, MixedModeSettings,
                                               parse_modes)
from control_worker.control.ramp_hold import ConvergenceTimeout, RampHoldSettings
from control_worker.scenarios import SCENARIOS, iter_scenario, start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen

EXPERIMENTS = {  # scenario: (axial compression N, tolerance N, driven axis)
    "aluminum-lateral-axial": (1350.0, 50.0, 0),
    "rc-pier-lateral-axial": (4448.0, 40.0, 0),
    "rc-pier-torsion-axial": (2224.0, 40.0, 5),
}


@dataclass(frozen=True)
class Run:
    """A scenario's steps and, at the end of each, the plant's truth (SI units)."""

    steps: list
    true_loads: np.ndarray          # (steps, 6): the specimen's answer to the true pose
    true_displacements: np.ndarray  # (steps, 6): true pose − the pose it was attached at


@functools.cache
def _run(name: str) -> Run:
    """``iter_scenario(name)`` itself, with its box recorded as ``start_box`` builds it."""
    boxes = []
    build = scenarios.start_box

    def recording_start_box(*args, **kwargs):
        runner = build(*args, **kwargs)
        boxes.append(runner.daq.box)
        return runner

    steps, loads, displacements = [], [], []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(scenarios, "start_box", recording_start_box)
        for step in iter_scenario(name):
            (box,) = boxes
            steps.append(step)
            loads.append(box.loads.copy())
            displacements.append(box.pose - np.array(box.attach_events[-1].pose))
    return Run(steps, np.array(loads), np.array(displacements))


def _steps(name: str):
    return _run(name).steps


@pytest.fixture(params=sorted(EXPERIMENTS))
def experiment(request):
    return request.param, _steps(request.param)


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_the_specimen_carries_the_target_load_at_every_step(name):
    # Fz as the specimen carries it (0.0-44 N from the target, within 50 / 40 / 40 N),
    # not the controller's reading; the reading agrees with it to 0.1-0.3 N of noise.
    run = _run(name)
    axial, tolerance, _ = EXPERIMENTS[name]
    assert len(run.steps) == len(SCENARIOS[name].targets)
    assert np.all(np.abs(run.true_loads[:, 2] - axial) <= tolerance)
    measured = np.array([s.loads for s in run.steps])
    np.testing.assert_allclose(measured[:, 2], run.true_loads[:, 2], rtol=0, atol=2.0)
    iterations = [s.iterations for s in run.steps]
    # Reported in the closing note; the bound is the controller's own cap.
    print(f"\n{name}: iterations per step mean {np.mean(iterations):.2f}, max {max(iterations)}")
    assert max(iterations) < MixedModeSettings().max_iterations


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_displacement_axes_follow_their_targets(name):
    run = _run(name)
    axis = EXPERIMENTS[name][2]
    targets = np.array([s.target[axis] for s in run.steps])
    # The platform's true displacement (x: ≤ 13 µm off; θz: ≤ 0.18 mrad) within the stroke
    # tolerances mapped to Cartesian (0.02 mm ≈ 0.02 mm in x, 0.01 mm over the ~0.25 m
    # Z-actuator spacing ≈ 0.005° in θz), with margin.
    bound = 0.03e-3 if axis < 3 else math.radians(0.02)
    assert np.abs(targets - run.true_displacements[:, axis]).max() < bound


def test_hysteresis_and_axial_shortening(experiment):
    # Figs. 5.11, 5.13, 5.14: closed loops that dissipate energy, and the axial
    # displacement under constant compression creeping down (+z) over the cycles.
    name, steps = experiment
    axis = EXPERIMENTS[name][2]
    u = np.array([s.measured[axis] for s in steps])
    f = np.array([s.loads[axis] for s in steps])
    energy = -np.trapezoid(u, f)        # loop area ∮ f du, positive when dissipating
    assert energy > 0
    z_at_zero = [s.measured[2] for s in steps if abs(s.target[axis]) < 1e-12]
    if name != "rc-pier-torsion-axial":
        assert z_at_zero[-1] - z_at_zero[0] > 0.02e-3
    else:
        assert z_at_zero[-1] >= z_at_zero[0]


def test_rc_pier_goes_inelastic():
    steps = _steps("rc-pier-lateral-axial")
    x = np.array([s.measured[0] for s in steps])
    fx = np.array([s.loads[0] for s in steps])
    peak = np.argmax(np.abs(x))
    secant = abs(fx[peak] / x[peak])
    elastic = make_specimen("rc-pier").elastic_stiffness()[0, 0]
    assert secant < 0.2 * elastic             # far past yield at 10 mm
    # The Broyden-updated lateral stiffness followed the softening.
    assert steps[-1].stiffness[0, 0] < 0.5 * elastic


@pytest.fixture
def welded_box():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.3)
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")), settings)
    k = make_specimen("linear-beam-column").elastic_stiffness()
    return runner, k


def test_axial_force_and_both_moments_held_while_x_moves(welded_box):
    # Fz = 1000 N, Mx = My = 0 in load control: the column becomes a cantilever
    # with a free top rotation, so Fx/x = 3·E·Iy/L³ (a quarter of the guided 12EI/L³).
    # 40 N on Fz: one step of the 16-bit command DAC on a Z actuator (0.78 µm) is
    # ~30 N on this 125 kN/mm column, so 20 N is below what the box can resolve.
    runner, k = welded_box
    mixed = MixedModeSettings(load_tolerance=(40.0, 40.0, 40.0, 2.0, 2.0, 2.0),
                              directional=RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.3),
                              iterative=RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.3))
    controller = MixedModeController(runner, k, mixed)
    load_axes = {"z", "rx", "ry"}
    p = make_specimen("linear-beam-column").params
    cantilever = 3 * p.E * p.Iy / p.L ** 3
    box = runner.daq.box
    for x in (1e-3, 2e-3, 3e-3):
        r = controller.run_step([x, 0.0, 1000.0, 0.0, 0.0, 0.0], load_axes)
        # The column's own answer to where the platform ended, from its stiffness matrix
        # (a linear specimen): Fz, Mx, My on target, Fx/x the cantilever's.
        displacement = box.pose - np.array(box.attach_events[-1].pose)
        truth = k @ displacement
        assert abs(truth[2] - 1000.0) <= 40.0
        assert abs(truth[3]) <= 2.0 and abs(truth[4]) <= 2.0
        assert truth[0] / displacement[0] == pytest.approx(cantilever, rel=0.03)
        assert displacement[0] == pytest.approx(r.target[0], abs=0.03e-3)
        assert displacement[4] != pytest.approx(0.0, abs=1e-4)   # the top rotated freely
        np.testing.assert_allclose(r.loads[:3], truth[:3], rtol=0, atol=5.0)


def test_broyden_update_satisfies_the_secant_condition(welded_box):
    runner, k = welded_box
    controller = MixedModeController(runner, k)
    baseline = runner.run_step(runner.target_pose)
    controller._last_u, controller._last_f = baseline.measured, baseline.loads
    before_u, before_f = baseline.measured, baseline.loads
    result = runner.run_step([1e-3, 0, 0, 0, 0, 0])
    assert controller._update_stiffness(result)
    du, df = result.measured - before_u, result.loads - before_f
    np.testing.assert_allclose(controller.stiffness @ du, df, rtol=1e-9, atol=1e-6)   # Eq. (5.12)


def test_broyden_update_skipped_below_noise(welded_box):
    runner, k = welded_box
    controller = MixedModeController(runner, k)
    baseline = runner.run_step(runner.target_pose)
    controller._last_u, controller._last_f = baseline.measured, baseline.loads
    again = runner.run_step(runner.target_pose)      # no motion: only noise in Δu
    assert not controller._update_stiffness(again)
    np.testing.assert_array_equal(controller.stiffness, k)


def test_stiffness_stays_within_its_bounds(welded_box):
    runner, k = welded_box
    controller = MixedModeController(runner, k, MixedModeSettings(stiffness_bounds=(0.5, 1.5)))
    baseline = runner.run_step(runner.target_pose)
    controller._last_u, controller._last_f = baseline.measured, baseline.loads
    fake = runner.run_step([1e-3, 0, 0, 0, 0, 0])
    fake.loads = fake.loads * 10.0                   # a measurement 10x too stiff
    controller._update_stiffness(fake)
    diag = np.diag(controller.stiffness)
    assert np.all(diag <= 1.5 * np.diag(k) + 1e-9) and np.all(diag >= 0.5 * np.diag(k) - 1e-9)


def test_iteration_cap_fails_clearly_and_holds(welded_box):
    runner, k = welded_box
    # A gain of 0.01 cannot close a 1 kN gap in two iterations.
    controller = MixedModeController(runner, k, MixedModeSettings(gain=(0.01,) * 6, max_iterations=2))
    with pytest.raises(MixedModeNotConverged, match="load on z"):
        controller.run_step([0.0, 0.0, 1000.0, 0.0, 0.0, 0.0], {"z"})
    held = list(runner.command)
    runner.hold(200)
    assert runner.command == held


def test_an_unreachable_load_ends_the_step_and_holds(welded_box):
    # 20 kN of compression: the three Z actuators (4448 N each) cannot carry it. The
    # integrator stops near their capacity (anti-windup), the strokes never converge,
    # and the step fails instead of returning a result.
    runner, k = welded_box
    ramp = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.3, convergence_timeout_s=3.0)
    controller = MixedModeController(runner, k, MixedModeSettings(directional=ramp, iterative=ramp))
    with pytest.raises(ConvergenceTimeout):
        controller.run_step([0.0, 0.0, 20e3, 0.0, 0.0, 0.0], {"z"})
    box = runner.daq.box
    capacity = box.nominal_geometry.force_capacity_n
    assert box.loads[2] < 0.5 * 20e3                               # far from the target
    assert np.all(np.abs(box.forces) <= capacity)
    held = list(runner.command)
    runner.hold(200)
    assert runner.command == held
    assert issubclass(ConvergenceTimeout, StepFault)


def test_bad_modes_and_settings_are_rejected(welded_box):
    runner, k = welded_box
    with pytest.raises(ValueError, match="unknown DOF"):
        parse_modes({"w"})
    with pytest.raises(ValueError):
        parse_modes(["load"] * 5)
    assert parse_modes({"z"})[2] is ControlMode.LOAD
    with pytest.raises(ValueError):
        MixedModeSettings(gain=(0.0,) * 6)
    with pytest.raises(ValueError):
        MixedModeSettings(stiffness_bounds=(2.0, 3.0))
    with pytest.raises(ValueError, match="6x6"):
        MixedModeController(runner, np.eye(5))
    with pytest.raises(ValueError, match="positive diagonal"):
        MixedModeController(runner, -np.eye(6))
