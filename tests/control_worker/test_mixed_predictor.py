"""The load predictor of mixed-mode steps (beyond report §5.3): fewer iterative
ramps per step, and the report's algorithm unchanged with the predictor off."""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.control.load_predictor import LoadPredictor
from control_worker.control.mixed_mode import MixedModeController, MixedModeSettings
from control_worker.control.step_runner import StepResult
from control_worker.scenarios import scenario, start_box
from control_worker.simulation.config import SimulatedBoxConfig
from control_worker.simulation.specimens import make_specimen

KX, KZ = 5e6, 2e7          # lateral and axial stiffness of the model column, N/m
SHORTENING = 2.3e7         # f_z loses SHORTENING·x² (N/m²): ~1.5 kN at 8 mm of drift
AXIAL_N = 4000.0


class ModelBox:
    """A box for the algorithm alone: a column whose axial force drops as x² (P-Δ)
    behind a servo that moves the control point by ``follow`` of each z command change."""

    def __init__(self, follow: float = 1.0):
        self.target_pose = np.zeros(6)
        self.follow = follow
        self.pose = np.zeros(6)
        self.commands = []

    def run_step(self, command, settings=None) -> StepResult:
        command = np.asarray(command, dtype=float)
        previous = self.commands[-1] if self.commands else self.target_pose
        self.commands.append(command.copy())
        moved = command - previous
        moved[2] *= self.follow
        self.pose = self.pose + moved
        loads = np.zeros(6)
        loads[0] = KX * self.pose[0]
        loads[2] = KZ * self.pose[2] - SHORTENING * self.pose[0] ** 2
        zeros = np.zeros(6)
        return StepResult(step=len(self.commands), target=command, target_strokes=zeros,
                          measured=self.pose.copy(), loads=loads, strokes=zeros, forces=zeros,
                          commands=zeros, iterations=0, converged=True, convergence_time_s=0.0,
                          duration_s=0.0)


def _stiffness() -> np.ndarray:
    return np.diag([KX, KX, KZ, 1e4, 1e4, 1e4])


def _sine(amplitudes_m) -> list[np.ndarray]:
    targets = []
    for a in amplitudes_m:
        for x in a * np.sin(np.arange(8) * np.pi / 4):
            targets.append(np.array([x, 0.0, AXIAL_N, 0.0, 0.0, 0.0]))
    return targets


def _iterations(predictor: bool, follow: float = 1.0) -> list[int]:
    box = ModelBox(follow)
    settings = MixedModeSettings(load_tolerance=(40.0,) * 3 + (5.0,) * 3, predictor=predictor)
    controller = MixedModeController(box, _stiffness(), settings)
    steps = [controller.run_step(t, {"z"}) for t in _sine((2e-3, 4e-3, 6e-3, 8e-3))]
    assert all(abs(s.load_error[2]) <= 40.0 for s in steps)
    return [s.iterations for s in steps]


def test_the_curvature_of_the_coupling_predicts_the_axial_command():
    # A quadratic coupling: the last step's secant has the wrong sign whenever the
    # drift crosses zero; with the curvature the directional ramp lands on the load.
    with_predictor = _iterations(True)
    assert sum(with_predictor[4:]) == 0
    assert sum(_iterations(False)[4:]) >= 24


def test_the_follow_ratio_is_learned_from_the_iterative_ramps():
    box = ModelBox(follow=0.5)
    controller = MixedModeController(box, _stiffness(), MixedModeSettings())
    first = controller.run_step([0.0, 0.0, AXIAL_N, 0.0, 0.0, 0.0], {"z"})
    for _ in range(3):
        controller.run_step([0.0, 0.0, AXIAL_N + 500.0, 0.0, 0.0, 0.0], {"z"})
        controller.run_step([0.0, 0.0, AXIAL_N, 0.0, 0.0, 0.0], {"z"})
    assert controller.predictor.follow_ratio[2] == pytest.approx(0.5, abs=0.01)
    late = controller.run_step([0.0, 0.0, AXIAL_N + 500.0, 0.0, 0.0, 0.0], {"z"})
    assert late.iterations < first.iterations
    assert sum(_iterations(True, follow=0.5)) < 0.5 * sum(_iterations(False, follow=0.5))


def test_with_the_predictor_off_the_directional_ramp_holds_the_load_axes():
    # Eq. 5.8: the load-controlled axes stay at their last command.
    box = ModelBox()
    controller = MixedModeController(box, _stiffness(), MixedModeSettings(predictor=False))
    controller.run_step([1e-3, 0.0, AXIAL_N, 0.0, 0.0, 0.0], {"z"})
    held = controller.command[2]
    before = len(box.commands)
    controller.run_step([2e-3, 0.0, AXIAL_N, 0.0, 0.0, 0.0], {"z"})
    assert box.commands[before][2] == held
    assert box.commands[before][0] == 2e-3
    assert controller.predictor is None


def test_predicted_increments_are_capped():
    predictor = LoadPredictor(max_increment=(1e-3,) * 3 + (0.01,) * 3, noise_floor=(3e-6,) * 6)
    step = predictor.directional(_stiffness(), np.array([0.0, 0.0, 1e6, 0.0, 0.0, 0.0]),
                                 np.zeros(6), np.zeros(6), [2])
    np.testing.assert_array_equal(step, [1e-3])
    np.testing.assert_array_equal(predictor.command_increment(np.array([-5e-3]), [2]), [-1e-3])


def test_a_small_move_keeps_the_load_axes_unless_the_load_is_off():
    # A hybrid step's increment (50 µm) measures no secant: the coupling is left out and,
    # the last load being within tolerance, the load axes stay put (Eq. 5.8); a 1 mm
    # step predicts the coupling; a load outside its tolerance is corrected either way.
    stiffness = _stiffness()
    stiffness[2, 0] = -1e6                          # f_z falls 1 kN per mm of x
    predictor = LoadPredictor(max_increment=(1e-3,) * 3 + (0.01,) * 3, noise_floor=(3e-6,) * 6,
                              load_tolerance=(40.0,) * 6)
    last_f = np.array([0.0, 0.0, AXIAL_N - 10.0, 0.0, 0.0, 0.0])
    target = np.array([50e-6, 0.0, AXIAL_N, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(predictor.directional(stiffness, target, np.zeros(6), last_f, [2]), [0.0])
    target[0] = 1e-3
    step = predictor.directional(stiffness, target, np.zeros(6), last_f, [2])
    np.testing.assert_allclose(step, [(10.0 + 1e6 * 1e-3) / KZ])
    target[0], last_f[2] = 50e-6, AXIAL_N - 400.0
    np.testing.assert_allclose(predictor.directional(stiffness, target, np.zeros(6), last_f, [2]),
                               [400.0 / KZ])


def test_rc_pier_protocol_converges_mostly_in_the_directional_ramp():
    # The target on the bench protocol (Fig. 5.13, seed 0): mean <= 1.3
    # iterative ramps per step, max <= 3, every step within tolerance. With the
    # predictor off: mean 2.31, max 4 (seeds 1 and 2 with the predictor: 0.73 / 2, 0.92 / 3).
    chosen = scenario("rc-pier-lateral-axial")
    runner = start_box(SimulatedBoxConfig(specimen=chosen.specimen, seed=0), chosen.settings)
    stiffness = make_specimen(chosen.specimen.kind).elastic_stiffness()
    controller = MixedModeController(runner, stiffness, chosen.mixed)
    assert chosen.mixed.predictor
    steps = [controller.run_step(t, chosen.load_axes) for t in chosen.targets]
    iterations = [s.iterations for s in steps]
    print(f"\nrc-pier-lateral-axial with the predictor: mean {np.mean(iterations):.2f}, "
          f"max {max(iterations)}")
    assert np.mean(iterations) <= 1.3 and max(iterations) <= 3
    tolerance = np.array(chosen.mixed.load_tolerance)
    assert all(np.all(np.abs(s.load_error) <= tolerance) for s in steps)
