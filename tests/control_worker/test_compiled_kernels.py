"""The compiled kernels against their plain-Python references (decision 002).

Each kernel in ``control_worker/_kernels.c`` must give what its reference
gives: the actuators and the quantiser bit for bit (same operations in the
same order, no FMA contraction), the kinematics core to within the last
digits of the 6x6 inverse (Gauss-Jordan here, LAPACK there).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.geometry import preset
from control_worker.kinematics import Kinematics, KinematicsError
from control_worker.kinematics_core import DIVERGED, SINGULAR, ScalarCore
from control_worker.simulation.sensors import quantise_reference

try:
    from control_worker import _kernels
except ImportError:
    _kernels = None

pytestmark = pytest.mark.skipif(
    _kernels is None,
    reason="control_worker._kernels is not built (no C compiler when the package was installed)")

PRESETS = ["fifth-scale-left", "fifth-scale-right", "full-scale-left", "full-scale-right"]


def _cores(name: str, control_point=(0.0, 0.0, 0.0)):
    """(reference, compiled) cores of a preset, built the way Kinematics builds them."""
    kin = Kinematics(preset(name), control_point)
    pins = [tuple(a) + tuple(o) for a, o in zip(kin._r0.tolist(), kin._offset.tolist())]
    return ScalarCore(pins, kin.l0.tolist()), _kernels.KinematicsCore(pins, kin.l0.tolist())


def _random_poses(count: int, seed: int, scale=(0.02, 0.02, 0.02, 0.05, 0.05, 0.05)) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (count, 6)) * np.array(scale)


def test_the_solver_constants_are_the_references():
    from control_worker import kinematics_core

    for name in ("LENGTH_TOLERANCE_M", "MAX_ITERATIONS", "JACOBIAN_REFRESH", "FOLLOW_STEP",
                 "FOLLOW_REFRESH", "MAX_STEP"):
        assert getattr(_kernels, name) == getattr(kinematics_core, name), name


def test_kinematics_uses_the_compiled_core_unless_told_not_to(monkeypatch):
    monkeypatch.delenv("LBCB_OM_PURE_PYTHON", raising=False)
    assert type(Kinematics(preset("fifth-scale-left"))._core).__name__ == "KinematicsCore"
    monkeypatch.setenv("LBCB_OM_PURE_PYTHON", "1")
    assert type(Kinematics(preset("fifth-scale-left"))._core) is ScalarCore


@pytest.mark.parametrize("name", PRESETS)
def test_lengths_and_jacobian_rows_agree(name):
    reference, fast = _cores(name, (0.05, -0.1, 0.3))
    for pose in _random_poses(200, seed=1).tolist():
        np.testing.assert_allclose(fast.lengths(pose), reference.lengths(pose), rtol=0, atol=1e-15)
        np.testing.assert_allclose(fast.jacobian_rows(pose), reference.jacobian_rows(pose),
                                   rtol=0, atol=1e-14)


@pytest.mark.parametrize("name", PRESETS)
def test_forward_agrees_along_a_path_with_jumps_and_guesses(name):
    reference, fast = _cores(name, (0.0, 0.0, 0.2))
    kin = Kinematics(preset(name), (0.0, 0.0, 0.2))
    rng = np.random.default_rng(2)
    pose = np.zeros(6)
    iterations = []
    for k in range(600):
        # mostly servo-tick-sized motion, now and then a jump or a fresh guess
        jump = k % 50 == 0
        pose = pose + rng.normal(0, 3e-3 if jump else 2e-6, 6)
        pose = np.clip(pose, -0.03, 0.03)
        strokes = kin.inverse(pose).tolist()
        guess = pose.tolist() if k % 97 == 0 else None
        want, got = reference.forward(strokes, guess), fast.forward(strokes, guess)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert max(abs(a - b) for a, b in zip(fast.lengths(got), np.add(strokes, kin.l0))) <= 1e-12
        iterations.append((reference.last_iterations, fast.last_iterations))
        assert fast.failure == reference.failure == ""
    # the same modified Newton: the same number of iterations almost every time
    same = sum(a == b for a, b in iterations)
    assert same >= 0.98 * len(iterations)


def test_both_refuse_strokes_out_of_reach_the_same_way():
    reference, fast = _cores("fifth-scale-left")
    strokes = [5.0, -5.0, 5.0, -5.0, 5.0, 5.0]          # metres: no such pose
    assert reference.forward(strokes, [0.0] * 6) is None
    assert fast.forward(strokes, [0.0] * 6) is None
    assert fast.failure == reference.failure == DIVERGED
    assert math.isnan(fast.last_residual) or fast.last_residual > 1e-6
    # and the next good call starts afresh instead of from a diverged state
    good = [0.001] * 6
    np.testing.assert_allclose(fast.forward(good), reference.forward(good), atol=1e-12)


def test_both_report_a_singular_jacobian():
    # six actuators leaning out radially at 45°: none resists θz, so J_k is singular
    base = [(math.cos(a), math.sin(a), 0.0) for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)]
    pins = [(b[0], b[1], 0.0, 0.0, 0.0, 1.0) for b in base]
    reference, fast = ScalarCore(pins, [1.0] * 6), _kernels.KinematicsCore(pins, [1.0] * 6)
    for core in (reference, fast):
        assert core.forward([0.001] * 6, [0.0] * 6) is None
        assert core.failure == SINGULAR
        # statics need no inverse: the loads of six unit forces are still known
        assert core.tick_loads([1.0] * 6) == pytest.approx([0.0, 0.0, 6 / math.sqrt(2), 0.0, 0.0, 0.0],
                                                           abs=1e-12)


def test_kinematics_raises_for_a_failed_core():
    kin = Kinematics(preset("fifth-scale-left"))
    with pytest.raises(KinematicsError, match="did not converge"):
        kin.forward([5.0, -5.0, 5.0, -5.0, 5.0, 5.0], guess=np.zeros(6))


@pytest.mark.parametrize("name", ["fifth-scale-left", "full-scale-right"])
def test_follow_tick_loads_and_statics_agree(name):
    reference, fast = _cores(name, (0.0, 0.0, 0.4))
    kin = Kinematics(preset(name), (0.0, 0.0, 0.4))
    rng = np.random.default_rng(3)
    times = np.arange(3000) * 1e-3
    path = np.outer(np.sin(2 * math.pi * 0.5 * times), [0.004, 0.002, 0.001, 0.002, 0.003, 0.02])
    path[1500] += 2e-4                      # one tick that moves too far: falls back to forward
    for pose in path:
        strokes = kin.inverse(pose).tolist()
        want, got = reference.follow(strokes), fast.follow(strokes)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        loads = rng.normal(0, 1e4, 6).tolist()
        np.testing.assert_allclose(fast.follow_forces(loads), reference.follow_forces(loads),
                                   rtol=1e-9, atol=1e-9)
        forces = rng.normal(0, 1e4, 6).tolist()
        np.testing.assert_allclose(fast.tick_loads(forces), reference.tick_loads(forces),
                                   rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fast.last_pose, reference.last_pose, atol=1e-12)
    # strokes that are not numbers (a diverged plant) give no pose, in both
    broken = [math.nan] + [0.0] * 5
    assert reference.follow(broken) is None and fast.follow(broken) is None
    assert reference.failure == fast.failure == DIVERGED


def test_the_core_takes_lists_tuples_and_arrays_and_refuses_the_rest():
    _, fast = _cores("fifth-scale-left")
    pose = [0.001, -0.002, 0.003, 0.01, -0.02, 0.03]
    want = fast.lengths(pose)
    assert fast.lengths(tuple(pose)) == want
    assert fast.lengths(np.array(pose)) == want
    assert fast.lengths(np.array(pose, dtype=np.float32)) == pytest.approx(want, abs=1e-7)
    for bad in ([1.0] * 5, [1.0] * 7, ["a"] * 6, None, 3.0):
        with pytest.raises((ValueError, TypeError)):
            fast.lengths(bad)
    with pytest.raises(TypeError):
        fast.forward()
    # never initialised (no pins): no crash, and no pose either
    bare = _kernels.KinematicsCore.__new__(_kernels.KinematicsCore)
    assert bare.failure == "" and bare.forward([0.0] * 6) is None and bare.failure


def test_quantise_kernel_is_bit_for_bit_the_reference():
    quantise = _kernels.quantise
    rng = np.random.default_rng(5)
    full = [0.0762, 0.0762, 0.0508, 0.0508, 0.0508, 0.0508]
    step = [2 * f / 2**18 for f in full]
    per = [1 / s for s in step]
    for _ in range(2000):
        values = rng.normal(0, 0.05, 6).tolist()       # some past full scale: clipped
        noise = rng.normal(0, 1e-5, 6).tolist()
        assert quantise(values, noise, full, per, step) == quantise_reference(values, noise, full, per, step)
    with pytest.raises(ValueError):
        quantise([0.0] * 5, [0.0] * 6, full, per, step)
    # a broken channel reads NaN (and trips the limits); an infinite one reads full scale
    values = [math.nan, math.inf, -math.inf, 0.0, 0.0, 0.0]
    for readings in (quantise(values, [0.0] * 6, full, per, step),
                     quantise_reference(values, [0.0] * 6, full, per, step)):
        assert math.isnan(readings[0]) and readings[1:3] == [full[1], -full[2]]


@pytest.mark.parametrize("make", [ScalarCore, lambda p, l0: _kernels.KinematicsCore(p, l0)])
def test_a_returned_pose_is_the_callers_own(make):
    reference, _ = _cores("fifth-scale-left")
    core = make(reference._pins, reference._l0)
    strokes = [0.001, 0.0, 0.0, 0.0, 0.0, 0.0]
    pose = core.forward(strokes, [0.0] * 6)
    pose[0] = 99.0                                   # the caller scribbles on it
    again = core.forward(strokes)
    assert again[0] != 99.0 and core.last_pose[0] != 99.0
    followed = core.follow(strokes)
    followed[1] = 99.0
    assert core.last_pose[1] != 99.0


def test_the_worker_log_says_which_kernels_run(monkeypatch):
    from control_worker import compiled

    monkeypatch.delenv("LBCB_OM_PURE_PYTHON", raising=False)
    assert compiled.describe().startswith("compiled")
    monkeypatch.setenv("LBCB_OM_PURE_PYTHON", "1")
    assert compiled.describe() == "plain-Python references (LBCB_OM_PURE_PYTHON=1)"
    monkeypatch.setattr(compiled, "_kernels", None)
    assert "not built" in compiled.describe() and compiled.kernel("quantise") is None
