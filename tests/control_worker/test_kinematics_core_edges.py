"""The plain-Python kinematics core at its edges, on its own.

:class:`~control_worker.kinematics_core.ScalarCore` runs only where the
compiled core is not built or ``LBCB_OM_PURE_PYTHON=1``: everywhere else the
controller and the plant use ``_kernels.KinematicsCore``, so the suite reaches
the reference only through these tests and ``test_compiled_kernels.py``.
Written to kill the mutants ``make mutate`` found surviving
(docs/mutation-testing.md); the lengths are checked against rotation matrices
built here, the Jacobian against finite differences of the lengths.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.kinematics_core import DIVERGED, ScalarCore

try:
    from control_worker import _kernels
except ImportError:
    _kernels = None


def _pins_and_l0(name="fifth-scale-left", control_point=(0.0, 0.0, 0.2)):
    kin = Kinematics(preset(name), control_point)
    pins = [tuple(a) + tuple(o) for a, o in zip(kin._r0.tolist(), kin._offset.tolist())]
    return pins, kin.l0.tolist()


def _rotation(rx, ry, rz) -> np.ndarray:
    """R = Rz·Ry·Rx (the ZYX angles of Eq. 4.9), built from the three elementary rotations."""
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


POSE = [0.004, -0.003, 0.002, 0.03, -0.02, 0.05]


def test_lengths_are_eq_4_9_from_rotation_matrices():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    rot = _rotation(*POSE[3:])
    expected = [np.linalg.norm(rot @ p[:3] + np.array(p[3:]) + POSE[:3]) for p in pins]
    assert core.lengths(POSE) == pytest.approx(expected, abs=1e-15)
    assert core.lengths([0.0] * 6) == pytest.approx(l0, abs=1e-15)


def test_jacobian_rows_are_the_derivative_of_the_lengths():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    rows = np.array(core.jacobian_rows(POSE))
    h = 1e-7
    for k in range(6):
        up, down = list(POSE), list(POSE)
        up[k] += h
        down[k] -= h
        numeric = (np.array(core.lengths(up)) - np.array(core.lengths(down))) / (2 * h)
        assert rows[:, k] == pytest.approx(numeric, rel=1e-6, abs=1e-9), k


def test_a_fresh_core_reports_no_solve_yet():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    assert (core.last_pose, core.last_iterations, core.last_residual, core.failure) == ([0.0] * 6, 0, 0.0, "")
    if _kernels is not None:                     # the compiled twin starts the same
        fast = _kernels.KinematicsCore(pins, l0)
        assert (fast.last_pose, fast.last_iterations, fast.last_residual, fast.failure) == (
            [0.0] * 6, 0, 0.0, "")


@pytest.mark.parametrize("pins, l0", [
    ([(0.0,) * 6] * 5, [1.0] * 6), ([(0.0,) * 5] * 6, [1.0] * 6), ([(0.0,) * 6] * 6, [1.0] * 5),
])
def test_the_core_needs_six_pins_of_six_floats_and_six_lengths(pins, l0):
    with pytest.raises(ValueError, match="^a core needs 6 pins of 6 floats and 6 initial lengths$"):
        ScalarCore(pins, l0)


def test_forward_solves_eq_4_9_and_reports_its_residual():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    strokes = (np.array(ScalarCore(pins, l0).lengths(POSE)) - l0).tolist()
    pose = core.forward(strokes)
    assert pose == pytest.approx(POSE, abs=1e-10)
    assert 0 < core.last_iterations < 10 and core.last_residual <= 1e-12 and core.failure == ""
    again = core.forward(strokes)                            # the same target: no iteration at all
    assert again == pose and core.last_iterations == 0
    assert again is not core.last_pose


def test_a_far_guess_is_damped_and_still_converges():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    strokes = (np.array(core.lengths(POSE)) - l0).tolist()
    pose = core.forward(strokes, guess=[0.3, -0.3, 0.3, 0.0, 0.0, 0.0])      # 0.3 m off each way
    assert pose == pytest.approx(POSE, abs=1e-10)
    assert core.last_iterations >= 3                        # at most 0.2 m per iteration


def test_forward_gives_up_after_its_iterations_and_starts_afresh():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    assert core.forward([5.0, -5.0, 5.0, -5.0, 5.0, 5.0], guess=[0.0] * 6) is None
    assert core.failure == DIVERGED and core.last_pose == [0.0] * 6
    strokes = (np.array(core.lengths(POSE)) - l0).tolist()
    assert core.forward(strokes) == pytest.approx(POSE, abs=1e-10) and core.failure == ""


def test_follow_takes_one_newton_step_for_a_small_motion_and_solves_a_large_one():
    pins, l0 = _pins_and_l0()
    core, solver = ScalarCore(pins, l0), ScalarCore(pins, l0)
    near = [v * 1e-3 for v in POSE]                           # a tick's motion: a few µm
    strokes = (np.array(solver.lengths(near)) - l0).tolist()
    assert core.follow(strokes) == pytest.approx(near, abs=1e-10)
    far = (np.array(solver.lengths(POSE)) - l0).tolist()     # mm at once: the iterated solve
    assert core.follow(far) == pytest.approx(POSE, abs=1e-10) and core.last_residual <= 1e-12


def test_follow_forces_are_the_statics_of_the_loads():
    pins, l0 = _pins_and_l0()
    core = ScalarCore(pins, l0)
    core.follow((np.array(core.lengths(POSE)) - l0).tolist())
    loads = [1000.0, -500.0, 2000.0, 30.0, -20.0, 10.0]
    forces = core.follow_forces(loads)
    # follow_forces uses the cached J_k (evaluated within JACOBIAN_REFRESH of the pose),
    # tick_loads one evaluated at the pose: the two agree to the pose change in between
    assert core.tick_loads(forces) == pytest.approx(loads, rel=1e-4)


def test_the_iteration_budget_is_max_iterations_corrections(monkeypatch):
    from control_worker import kinematics_core

    pins, l0 = _pins_and_l0()
    strokes = (np.array(ScalarCore(pins, l0).lengths(POSE)) - l0).tolist()
    probe = ScalarCore(pins, l0)
    probe.forward(strokes, guess=[0.0] * 6)
    needed = probe.last_iterations
    assert needed >= 2
    monkeypatch.setattr(kinematics_core, "MAX_ITERATIONS", needed)
    exact = ScalarCore(pins, l0)
    assert exact.forward(strokes, guess=[0.0] * 6) == pytest.approx(POSE, abs=1e-10)
    monkeypatch.setattr(kinematics_core, "MAX_ITERATIONS", needed - 1)
    short = ScalarCore(pins, l0)
    assert short.forward(strokes, guess=[0.0] * 6) is None and short.failure == DIVERGED
