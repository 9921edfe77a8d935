"""Mixed-mode control at its edges, on a plant of known linear stiffness.

The step's plan (:meth:`MixedModeController.procedure`) is driven here by hand:
each ramp it asks for is answered by a linear spring f = K·u that reaches its
command exactly, so every Broyden update (Eqs. 5.9-5.12), increment (Eq. 5.14),
exit test (Eq. 5.18) and cap can be checked number by number. Written to kill
the mutants ``make mutate`` found surviving (docs/mutation-testing.md).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from pydantic import ValidationError

from control_worker.control.mixed_mode import (ControlMode, MixedModeController, MixedModeNotConverged,
                                               MixedModeSettings, MixedStepResult, parse_modes)
from control_worker.control.step_runner import StepResult

K0 = np.diag([1e6, 2e6, 4e6, 1e4, 2e4, 4e4])          # N/m, N·m/rad
OFF = MixedModeSettings(predictor=False)
Z_LOAD = {"z"}


def _result(pose, loads) -> StepResult:
    zeros = np.zeros(6)
    return StepResult(step=0, target=np.array(pose), target_strokes=zeros, measured=np.array(pose, float),
                      loads=np.array(loads, float), strokes=zeros + 1e-3, forces=zeros + 10.0,
                      commands=zeros + 2e-3, iterations=0, converged=True, convergence_time_s=0.0,
                      duration_s=0.0)


class Spring:
    """A plant that reaches each command exactly and answers f = K·u + f0."""

    def __init__(self, stiffness, preload=np.zeros(6)):
        self.stiffness, self.preload = np.array(stiffness, float), np.array(preload, float)
        self.requests: list[tuple[np.ndarray, object]] = []

    def __call__(self, command, settings) -> StepResult:
        self.requests.append((np.array(command), settings))
        return _result(command, self.stiffness @ command + self.preload)


def _controller(settings=OFF, stiffness=K0, start=np.zeros(6)) -> MixedModeController:
    return MixedModeController(SimpleNamespace(target_pose=np.array(start)), stiffness, settings)


def _drive(controller, target, modes, plant) -> MixedStepResult:
    procedure = controller.procedure(target, modes)
    request = next(procedure)
    while True:
        try:
            request = procedure.send(plant(*request))
        except StopIteration as done:
            return done.value


# ---- settings and modes --------------------------------------------------------------------
@pytest.mark.parametrize("field, refused, accepted", [
    ("load_tolerance", (50.0,) * 5 + (0.0,), (50.0,) * 6),
    ("max_increment", (0.0,) * 6, (1e-4,) * 6),
    ("noise_floor", (-1e-6,) * 6, (1e-6,) * 6),
    ("gain", (0.0,) * 6, (0.01,) * 6), ("gain", (1.6,) * 6, (1.5,) * 6),
    ("stiffness_bounds", (0.0, 20.0), (0.01, 20.0)), ("stiffness_bounds", (1.0, 20.0), (0.99, 20.0)),
    ("stiffness_bounds", (0.02, 1.0), (0.02, 1.01)),
    ("max_iterations", 0, 1), ("max_iterations", 201, 200),
])
def test_settings_bounds(field, refused, accepted):
    with pytest.raises(ValidationError):
        MixedModeSettings(**{field: refused})
    assert getattr(MixedModeSettings(**{field: accepted}), field) == accepted


def test_default_ramps_are_the_reports():
    s = MixedModeSettings()
    assert (s.directional.ramp_time_s, s.directional.hold_time_s) == (2.0, 1.0)
    assert (s.iterative.ramp_time_s, s.iterative.hold_time_s) == (1.0, 0.5)
    assert s.predictor and s.jacobian_inverse == "submatrix" and s.max_iterations == 20


def test_modes_from_names_or_a_set_of_load_axes():
    load, disp = ControlMode.LOAD, ControlMode.DISPLACEMENT
    assert parse_modes({"z", "rx"}) == (disp, disp, load, load, disp, disp)
    assert parse_modes(frozenset()) == (disp,) * 6
    assert parse_modes(["load"] + ["displacement"] * 5) == (load,) + (disp,) * 5
    with pytest.raises(ValueError, match=r"unknown DOF names \['q'\]; use x, y, z, rx, ry, rz"):
        parse_modes({"q", "z"})
    with pytest.raises(ValueError, match="six control modes are needed, got 5"):
        parse_modes(["load"] * 5)


FINITE = "^the initial stiffness Jacobian must be a finite 6x6 matrix$"


@pytest.mark.parametrize("stiffness, message", [
    (np.eye(5), FINITE), (np.diag([1.0] * 5 + [np.nan]), FINITE),
    (np.diag([1.0] * 5 + [0.0]), "^the initial stiffness Jacobian needs a positive diagonal$"),
])
def test_initial_stiffness_is_checked(stiffness, message):
    with pytest.raises(ValueError, match=message):
        _controller(stiffness=stiffness)


def test_initial_stiffness_is_taken_as_floats_whatever_its_scale():
    soft = _controller(stiffness=np.diag([1e6, 1e6, 1e6, 0.5, 0.5, 0.5]))   # N·m/rad below 1
    assert soft.stiffness[3, 3] == 0.5
    whole = _controller(stiffness=np.diag([1000000, 2000000, 4000000, 10000, 20000, 40000]).tolist())
    assert whole.stiffness.dtype == np.float64 and np.array_equal(whole.stiffness, K0)


def test_a_bad_target_is_refused_by_name():
    with pytest.raises(ValueError, match="^target must have 6 values"):
        next(_controller().procedure([0.0] * 5, Z_LOAD))


# ---- one step on a known spring ----------------------------------------------------------------
def test_a_step_on_the_assumed_stiffness_follows_eq_5_14_and_converges():
    settings = MixedModeSettings(predictor=False, gain=(0.5,) * 6, max_increment=(1.0,) * 6)
    controller = _controller(settings, start=[1e-3, 0, 0, 0, 0, 0])
    plant = Spring(K0)
    result = _drive(controller, [2e-3, 0, -2000.0, 0, 0, 0], Z_LOAD, plant)
    commands = [c for c, _ in plant.requests]
    # baseline where the box is, then the directional ramp: x to its target, z held (Eq. 5.8)
    assert np.array_equal(commands[0], [1e-3, 0, 0, 0, 0, 0]) and plant.requests[0][1] is settings.iterative
    assert np.array_equal(commands[1], [2e-3, 0, 0, 0, 0, 0]) and plant.requests[1][1] is settings.directional
    # each iterative ramp halves the z error: Δu = 0.5 · e / K_zz
    z = [c[2] for c in commands[2:]]
    assert z[0] == pytest.approx(-2000.0 * 0.5 / 4e6, rel=1e-12)
    assert z[1] == pytest.approx(-2000.0 * 0.75 / 4e6, rel=1e-12)
    assert all(s is settings.iterative for _, s in plant.requests[2:])
    # stops at the first ramp within 50 N (Eq. 5.18): 2000 · 0.5^k ≤ 50 from k = 6
    assert result.iterations == 6 and len(result.ramps) == 7 and result.converged
    assert result.loads[2] == pytest.approx(-2000.0 + 2000.0 / 64, rel=1e-12)
    assert result.step == 1 and controller.step_count == 1
    assert np.array_equal(result.command, commands[-1]) and np.array_equal(controller.command, commands[-1])
    assert result.modes[2] is ControlMode.LOAD and result.load_axes == [2]
    assert result.broyden_updates == 7                     # the directional ramp and all six iterative
    assert np.array_equal(result.stiffness, controller.stiffness) and result.stiffness is not controller.stiffness


def test_the_load_tolerance_is_inclusive():
    settings = MixedModeSettings(predictor=False, load_tolerance=(50.0, 50.0, 500.0, 5.0, 5.0, 5.0))
    plant = Spring(K0, preload=[0, 0, -500.0, 0, 0, 0])     # already exactly 500 N from target
    result = _drive(_controller(settings), [0, 0, -1000.0, 0, 0, 0], Z_LOAD, plant)
    assert result.iterations == 0 and len(plant.requests) == 2


def test_the_next_step_starts_from_the_last_command_and_needs_no_baseline():
    controller = _controller(MixedModeSettings(predictor=False, max_increment=(1.0,) * 6))
    plant = Spring(K0)
    _drive(controller, [0, 0, -1000.0, 0, 0, 0], Z_LOAD, plant)
    held_z = controller.command[2]
    first = len(plant.requests)
    _drive(controller, [1e-3, 0, -1000.0, 0, 0, 0], Z_LOAD, plant)
    directional = plant.requests[first][0]
    assert directional[2] == held_z and directional[0] == 1e-3        # Eq. (5.19): carried
    assert controller.step_count == 2


def test_increments_are_capped_per_axis():
    settings = MixedModeSettings(predictor=False, gain=(1.0,) * 6, max_increment=(1e-3, 1e-3, 1e-4, 0.01, 0.01, 0.01))
    plant = Spring(K0)
    _drive(_controller(settings), [0, 0, -4000.0, 0, 0, 0], Z_LOAD, plant)   # 1 mm wanted at once
    z = [c[2] for c, _ in plant.requests[2:]]
    assert z[:3] == pytest.approx([-1e-4, -2e-4, -3e-4], rel=1e-12)


def test_iteration_cap_raises_naming_the_worst_axis_and_keeps_the_command():
    settings = MixedModeSettings(predictor=False, max_iterations=2, gain=(0.1,) * 6, max_increment=(1.0,) * 6)
    controller = _controller(settings)
    plant = Spring(K0)
    with pytest.raises(MixedModeNotConverged,
                       match=r"load on rx still -\d+\.\d from target after 2 iterations \(tolerance 5\); holding"):
        _drive(controller, [0, 0, -100.0, -1000.0, 0, 0], {"z", "rx"}, plant)
    assert len(plant.requests) == 4                                      # baseline, directional, 2 ramps
    assert np.array_equal(controller.command, plant.requests[-1][0])
    assert controller.step_count == 0


def test_diagonal_inverse_ignores_the_coupling_and_submatrix_uses_it():
    coupled = K0.copy()
    coupled[2, 3] = coupled[3, 2] = 1e5
    error = np.array([-1000.0, 10.0])
    submatrix = _controller(MixedModeSettings(predictor=False, gain=(1.0,) * 6, max_increment=(1.0,) * 6),
                            stiffness=coupled)
    diagonal = _controller(MixedModeSettings(predictor=False, gain=(1.0,) * 6, max_increment=(1.0,) * 6,
                                             jacobian_inverse="diagonal"), stiffness=coupled)
    sub = coupled[np.ix_([2, 3], [2, 3])]
    assert submatrix._increment(error, [2, 3]) == pytest.approx(np.linalg.solve(sub, error), rel=1e-12)
    assert diagonal._increment(error, [2, 3]) == pytest.approx(error / np.diag(sub), rel=1e-12)


def test_a_singular_load_submatrix_falls_back_to_the_diagonal():
    singular = K0.copy()
    singular[2, 3], singular[3, 2] = 2e5, 4e6 * 1e4 / 2e5             # det of the z-rx block = 0
    controller = _controller(MixedModeSettings(predictor=False, gain=(0.5,) * 6, max_increment=(1.0,) * 6),
                             stiffness=singular)
    step = controller._increment(np.array([-1000.0, 10.0]), [2, 3])
    assert step == pytest.approx([0.5 * -1000.0 / 4e6, 0.5 * 10.0 / 1e4], rel=1e-12)


# ---- Broyden (Eqs. 5.9-5.12) -----------------------------------------------------------------------
def _updated(controller, du, df) -> bool:
    controller._last_u, controller._last_f = np.zeros(6), np.zeros(6)
    return controller._update_stiffness(_result(du, df))


def test_broyden_satisfies_the_secant_condition():
    controller = _controller()
    du = np.array([1e-4, 0, 2e-4, 0, 0, 1e-3])
    df = np.array([150.0, 10.0, 900.0, 0.0, 1.0, 30.0])
    assert _updated(controller, du, df)
    assert controller.stiffness @ du == pytest.approx(df, rel=1e-9)
    assert np.array_equal(controller._last_u, du) and np.array_equal(controller._last_f, df)
    assert controller.skipped_updates == 0


def test_broyden_is_skipped_only_when_every_axis_is_below_its_noise_floor():
    floor = MixedModeSettings().noise_floor
    controller = _controller()
    below = np.array(floor) * 0.99
    assert not _updated(controller, below, K0 @ below * 3)
    assert np.array_equal(controller.stiffness, K0) and controller.skipped_updates == 1
    assert not _updated(controller, -below, K0 @ below * 3)
    assert controller.skipped_updates == 2
    one_above = below.copy()
    one_above[5] = floor[5]                                        # on the floor counts as motion
    assert _updated(controller, one_above, K0 @ one_above * 3)
    assert controller.skipped_updates == 2 and not np.array_equal(controller.stiffness, K0)


def test_broyden_keeps_each_diagonal_term_within_its_bounds():
    controller = _controller(MixedModeSettings(predictor=False, stiffness_bounds=(0.5, 2.0)))
    du = np.array([0, 0, 1e-3, 0, 0, 0])
    assert _updated(controller, du, [0, 0, 4e6 * 1e-3 * 10, 0, 0, 0])     # secant K_zz = 10 × K0
    assert controller.stiffness[2, 2] == 2.0 * 4e6
    assert _updated(controller, du, [0, 0, 4e6 * 1e-3 * 0.1, 0, 0, 0])    # secant 0.1 × K0
    assert controller.stiffness[2, 2] == 0.5 * 4e6
    assert controller.stiffness[0, 0] == 1e6                          # untouched axes keep theirs


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")   # inf · 0 in the outer product
def test_broyden_refuses_an_update_that_is_not_finite():
    controller = _controller()
    assert not _updated(controller, [1e-3, 0, 0, 0, 0, 0], [np.inf, 0, 0, 0, 0, 0])
    assert np.array_equal(controller.stiffness, K0) and controller.skipped_updates == 1


# ---- the step's record -------------------------------------------------------------------------------
def test_the_result_reports_errors_in_each_axis_own_quantity():
    modes = parse_modes({"z"})
    last = _result([1e-3, 0, 2e-4, 0, 0, 0], [5.0, 0, -980.0, 0, 0, 0])
    result = MixedStepResult(step=3, target=np.array([1.5e-3, 0, -1000.0, 0, 0, 0]), modes=modes,
                             command=np.array([1e-3, 0, 2e-4, 0, 0, 0]), measured=last.measured,
                             loads=last.loads, iterations=2, converged=True, stiffness=K0,
                             broyden_updates=3, ramps=[last])
    assert result.load_error == pytest.approx([0, 0, -20.0, 0, 0, 0])
    assert result.error == pytest.approx([5e-4, 0, -20.0, 0, 0, 0])
    d = result.to_dict()
    assert d["modes"] == ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    assert (d["step"], d["iterations"], d["converged"], d["broyden_updates"], d["ramps"]) == (3, 2, True, 3, 1)
    assert d["error"] == pytest.approx([5e-4, 0, -20.0, 0, 0, 0]) and d["load_error"][2] == pytest.approx(-20.0)
    assert d["target"] == [1.5e-3, 0, -1000.0, 0, 0, 0] and d["loads"][2] == -980.0
    assert d["command"] == [1e-3, 0, 2e-4, 0, 0, 0] and d["measured"] == [1e-3, 0, 2e-4, 0, 0, 0]
    assert d["stiffness"] == K0.tolist()
    assert (d["strokes"], d["forces"], d["commands"], d["target_strokes"]) == (
        [1e-3] * 6, [10.0] * 6, [2e-3] * 6, [0.0] * 6)


def test_a_displacement_only_step_leaves_the_predictors_memory_alone():
    coupled = K0.copy()
    coupled[2, 0] = 2e5                                           # z load follows x: a secant to learn
    controller = _controller(MixedModeSettings(), stiffness=coupled)
    plant = Spring(coupled)
    _drive(controller, [1e-3, 0, -1000.0, 0, 0, 0], Z_LOAD, plant)
    secant = controller.predictor._secant
    assert secant is not None and secant[0] == [2]
    result = _drive(controller, [2e-3, 0, 0, 0, 0, 0], set(), plant)     # every axis in displacement
    assert result.iterations == 0 and np.array_equal(result.command, [2e-3, 0, 0, 0, 0, 0])
    assert controller.predictor._secant is secant
