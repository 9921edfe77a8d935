"""Exact LBCB kinematics (Eqs. 4.7-4.9, App. A) against closed forms and the report.

Tolerances, and why:

* Round trip 1e-9 m / 1e-9 rad: forward stops at a length residual of 1e-12 m
  and ‖J_k⁻¹‖ is O(10) (lever arms ~0.1 m on the 1/5th box), so the pose error
  is ~1e-11; 1e-9 leaves two decades of margin yet catches any real error.
* Lengths of a solved pose 1e-12 m + 1e-14 m: forward's stopping test, recomputed
  by an independent model (``tests/independent_kinematics.py``: scipy's rotation,
  the pin distances written out), so a wrong Eq. (4.9) in the solver cannot pass
  it by agreeing with itself; 1e-14 m is a few ulps of a 0.4-2 m leg summed in
  another order.
* Closed forms 1e-13 m / 1e-9: pure translations and rotations about z whose
  strokes follow from the pins by Pythagoras (below); forward from them within
  the round-trip tolerance.
* Jacobian rtol 1e-6: central differences with h = 1e-6 have truncation error
  ~h²·l‴ ≈ 1e-12 and round-off ~eps·l/h ≈ 1e-10, far below 1e-6 of the entries.
* Report tables 0.2 mm / 0.25°: the report's pins differ slightly from the
  nominal (DESIGN §4) ones; the largest observed gap is 0.14 mm and 0.22°.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from independent_kinematics import IndependentKinematics

from control_worker.geometry import INCH_M, PRESETS, Geometry, GeometryError, preset
from control_worker.kinematics import (Kinematics, KinematicsError, euler_rate_matrix,
                                       rotation_matrix)

FIFTH_CAPACITY_M = np.array([0.0508, 0.0254, 0.0254])  # x, y, z half range, 1/5th
ALIGNMENT = rotation_matrix(0.3, -0.2, 0.5)             # a generic lab/specimen frame


def _scale(name: str) -> float:
    return 5.0 if name.startswith("full") else 1.0


def _sample_poses(rng, name: str, n: int, rot_deg: float = 3.0) -> np.ndarray:
    """Poses in a box: translations to 60 % of capacity, rotations to ``rot_deg``."""
    cap = 0.6 * FIFTH_CAPACITY_M * _scale(name)
    return np.hstack((rng.uniform(-1, 1, (n, 3)) * cap,
                      rng.uniform(-1, 1, (n, 3)) * math.radians(rot_deg)))


def _within_limits(kin: Kinematics, poses: np.ndarray):
    strokes = kin.inverse_many(poses)
    keep = np.all(np.abs(strokes) <= kin.geometry.stroke_limit_m, axis=1)
    return poses[keep], strokes[keep]


ROUND_TRIP_CASES = [(name, (0.0, 0.0, 0.0)) for name in PRESETS] + [
    ("fifth-scale-left", (0.0, 0.0, 0.3)), ("full-scale-right", (0.0, 0.0, 1.5))]


@pytest.mark.parametrize("name, control_point", ROUND_TRIP_CASES)
def test_round_trip_over_10000_poses(name, control_point):
    kin = Kinematics(preset(name), control_point)
    poses, strokes = _within_limits(kin, _sample_poses(np.random.default_rng(7), name, 13_000))
    assert len(poses) >= 10_000
    solved = np.array([kin.forward(s) for s in strokes])  # warm-started sequentially
    np.testing.assert_allclose(solved[:, :3], poses[:, :3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(solved[:, 3:], poses[:, 3:], rtol=0, atol=1e-9)


def test_round_trip_with_alignment():
    kin = Kinematics(preset("fifth-scale-left"), (0.05, 0.0, 0.3), alignment=ALIGNMENT)
    poses = _sample_poses(np.random.default_rng(8), "fifth-scale-left", 1500, rot_deg=2.0)
    solved = kin.forward_many(kin.inverse_many(poses))
    np.testing.assert_allclose(solved, poses, rtol=0, atol=1e-9)


@pytest.mark.parametrize("alignment", [None, ALIGNMENT])
def test_inverse_many_equals_inverse(alignment):
    kin = Kinematics(preset("full-scale-left"), (0.1, -0.2, 1.5), alignment=alignment)
    poses = _sample_poses(np.random.default_rng(9), "full-scale-left", 200)
    rows = np.array([kin.inverse(p) for p in poses])
    np.testing.assert_allclose(kin.inverse_many(poses), rows, rtol=0, atol=1e-14)
    np.testing.assert_allclose(rows, np.array([kin.lengths(p) for p in poses]) - kin.l0,
                               rtol=0, atol=1e-15)


@pytest.mark.parametrize("control_point, alignment", [
    ((0.0, 0.0, 0.0), None), ((0.05, -0.03, 0.3), None), ((0.05, -0.03, 0.3), ALIGNMENT)])
def test_jacobian_matches_central_differences(control_point, alignment):
    kin = Kinematics(preset("fifth-scale-left"), control_point, alignment=alignment)
    rng = np.random.default_rng(10)
    h = 1e-6
    for pose in _sample_poses(rng, "fifth-scale-left", 5, rot_deg=10.0):
        numeric = np.empty((6, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = h
            numeric[:, k] = (kin.lengths(pose + e) - kin.lengths(pose - e)) / (2 * h)
        analytic = kin.jacobian(pose)
        np.testing.assert_allclose(analytic, numeric, rtol=1e-6,
                                   atol=1e-6 * np.abs(numeric).max())


@pytest.mark.parametrize("control_point, alignment", [
    ((0.0, 0.0, 0.0), None), ((0.05, 0.02, 0.3), None), ((0.05, 0.02, 0.3), ALIGNMENT)])
def test_load_transform_does_the_virtual_work_of_the_actuators(control_point, alignment):
    """f·δl = F·δd + M·ω with ω = E(θ)·δθ, to second order in the motion."""
    kin = Kinematics(preset("fifth-scale-left"), control_point, alignment=alignment)
    rng = np.random.default_rng(11)
    for _ in range(5):
        pose = np.hstack((rng.uniform(-0.02, 0.02, 3), rng.uniform(-0.2, 0.2, 3)))
        forces = rng.normal(0.0, 2000.0, 6)
        loads = kin.loads_to_cartesian(forces, pose)
        direction = rng.normal(size=6)
        direction /= np.linalg.norm(direction)
        errors = []
        for eps in (1e-4, 1e-5):
            du = eps * direction
            work = forces @ (kin.lengths(pose + du) - kin.lengths(pose))
            omega = euler_rate_matrix(*pose[3:]) @ du[3:]
            errors.append(abs(work - (loads[:3] @ du[:3] + loads[3:] @ omega)))
            # First-order agreement; ω = δθ (no E) misses by ~1e-2 relative here.
            assert errors[-1] <= 1e-3 * eps * np.abs(forces).sum()
        assert errors[1] <= errors[0] / 30  # second order: ×10 smaller step, ~×100 error


@pytest.mark.parametrize("alignment", [None, ALIGNMENT])
def test_loads_to_actuators_inverts_loads_to_cartesian(alignment):
    kin = Kinematics(preset("full-scale-right"), (0.0, 0.1, 1.5), alignment=alignment)
    rng = np.random.default_rng(12)
    for pose in _sample_poses(rng, "full-scale-right", 10, rot_deg=5.0):
        forces = rng.normal(0.0, 5e5, 6)
        back = kin.loads_to_actuators(kin.loads_to_cartesian(forces, pose), pose)
        np.testing.assert_allclose(back, forces, rtol=0, atol=1e-9 * np.abs(forces).max())


# ---- closed forms: strokes of the 1/5th-scale left box by Pythagoras from its pins ----------
# Leg vectors p0 − q0 at zero stroke (inches, DESIGN §4): X1 and X2 (−13.825, 0, 4.63),
# Y1 (0, 11.0, 3.05), Z1-Z3 vertical, 11.175 long. Z1's platform pin is 5.6025 from the
# centre, Z2's and Z3's √(5.9775² + 4.8²).
X_RUN, X_RISE, Y_RUN, Y_RISE, Z_LEG = (v * INCH_M for v in (13.825, 4.63, 11.0, 3.05, 11.175))
Z_RADII = np.array([5.6025, math.hypot(5.9775, 4.8), math.hypot(5.9775, 4.8)]) * INCH_M


def _translation_strokes(dx: float, dz: float) -> np.ndarray:
    """Strokes for the platform moved by dx and dz (m): each leg's new hypotenuse."""
    x_leg = math.hypot(X_RUN - dx, X_RISE + dz) - math.hypot(X_RUN, X_RISE)
    y_leg = math.hypot(Y_RUN, dx, Y_RISE + dz) - math.hypot(Y_RUN, Y_RISE)
    z_leg = math.hypot(Z_LEG + dz, dx) - Z_LEG
    return np.array([x_leg, x_leg, y_leg, z_leg, z_leg, z_leg])


@pytest.mark.parametrize("dx, dz", [(0.0, 0.02), (0.0, -0.02), (0.04, 0.0), (-0.04, 0.0), (0.03, -0.015)])
def test_translations_in_the_xz_plane_match_pythagoras(dx, dz):
    kin = Kinematics(preset("fifth-scale-left"))
    pose = np.array([dx, 0.0, dz, 0.0, 0.0, 0.0])
    expected = _translation_strokes(dx, dz)
    np.testing.assert_allclose(kin.inverse(pose), expected, rtol=0, atol=1e-13)
    if dx == 0.0:     # +z moves the platform away from the base: the Z legs extend by exactly dz
        np.testing.assert_allclose(kin.inverse(pose)[3:], dz, rtol=0, atol=1e-13)
    np.testing.assert_allclose(kin.forward(expected), pose, rtol=0, atol=1e-9)


@pytest.mark.parametrize("rz_deg", [-5.0, 2.0, 5.0])
def test_rotation_about_z_stretches_the_vertical_legs_by_their_chord(rz_deg):
    """About the platform centre the Z pins move on horizontal circles: each leg's new length
    is √(L² + c²), with the chord c = 2·r·sin(θz/2) of its pin's circle."""
    kin = Kinematics(preset("fifth-scale-left"))
    rz = math.radians(rz_deg)
    pose = np.array([0.0, 0.0, 0.0, 0.0, 0.0, rz])
    chords = 2.0 * Z_RADII * math.sin(abs(rz) / 2.0)
    np.testing.assert_allclose(kin.inverse(pose)[3:], np.hypot(Z_LEG, chords) - Z_LEG, rtol=0, atol=1e-13)
    # X1 and X2 sit symmetric about y = 0: a rotation about z lengthens one, shortens the other.
    x1, x2 = kin.inverse(pose)[:2]
    assert x1 * x2 < 0 and (x1 > 0) == (rz > 0)


@pytest.mark.parametrize("name, control_point", [("fifth-scale-left", (0.0, 0.0, 0.3)),
                                                 ("full-scale-right", (0.1, -0.05, 1.5))])
def test_round_trip_through_an_independent_model(name, control_point):
    """Strokes from the independent model, poses back from the solver; and the loads as the
    leg forces' own force and moment balance about the control point."""
    kin = Kinematics(preset(name), control_point)
    independent = IndependentKinematics(preset(name), control_point)
    rng = np.random.default_rng(15)
    for pose in _sample_poses(rng, name, 200):
        strokes = independent.strokes(pose)
        np.testing.assert_allclose(kin.inverse(pose), strokes, rtol=0, atol=1e-14 * _scale(name))
        np.testing.assert_allclose(kin.forward(strokes), pose, rtol=0, atol=1e-9)
        forces = rng.normal(0.0, 2000.0, 6)
        np.testing.assert_allclose(kin.loads_to_cartesian(forces, pose),
                                   independent.loads_to_cartesian(forces, pose), rtol=0,
                                   atol=1e-9 * np.abs(forces).sum())


# Report Table 4.1 stroke paths (mm) and Tables 4.2-4.5 column u^c (mm, deg).
REPORT_PATHS = [
    ((45.72, 45.72, 0, 0, 0, 0), (-49.084, -3.218, -4.314, 0, 0, 0)),
    ((0, 0, 22.86, 0, 0, 0), (0.477, 23.835, -1.001, 0, 0, 0)),
    ((0, 0, 0, 20.32, 0, 0), (3.146, -3.12, 10.210, 0, -3.967, 0)),
    ((0, 0, 0, 0, 12.70, -12.70), (0.249, -12.908, -0.502, 6.093, -0.182, -2.021)),
]


@pytest.mark.parametrize("strokes_mm, expected", REPORT_PATHS)
def test_report_tables_4_2_to_4_5(strokes_mm, expected):
    pose = Kinematics(preset("fifth-scale-left")).forward(np.array(strokes_mm) * 1e-3)
    np.testing.assert_allclose(pose[:3] * 1e3, expected[:3], rtol=0, atol=0.2)
    np.testing.assert_allclose(np.degrees(pose[3:]), expected[3:], rtol=0, atol=0.25)


MIRROR = np.array([-1.0, 1.0, 1.0, 1.0, -1.0, -1.0])  # x, θy, θz change sign


@pytest.mark.parametrize("left, right", [("fifth-scale-left", "fifth-scale-right"),
                                         ("full-scale-left", "full-scale-right")])
@pytest.mark.parametrize("control_point", [(0.0, 0.0, 0.3), (0.1, 0.05, 0.3)])
def test_mirrored_presets(left, right, control_point):
    flip = np.array([-1.0, 1.0, 1.0])
    kin_left = Kinematics(preset(left), control_point)
    kin_right = Kinematics(preset(right), flip * control_point)
    poses = _sample_poses(np.random.default_rng(13), left, 300)
    strokes = kin_left.inverse_many(poses)
    np.testing.assert_allclose(kin_right.inverse_many(poses * MIRROR), strokes, rtol=0, atol=1e-14)
    # The map is not trivial: the unmirrored pose gives other strokes.
    assert np.abs(kin_right.inverse_many(poses) - strokes).max() > 1e-3
    np.testing.assert_allclose(kin_right.forward(strokes[0]), poses[0] * MIRROR, rtol=0, atol=1e-9)


def test_forward_raises_for_unreachable_strokes_and_recovers():
    kin = Kinematics(preset("fifth-scale-left"))
    for bad in ((10.0, 0, 0, 0, 0, 0), (0, 0, 0, -1.0, 0, 0), (-10.0,) * 6):
        with pytest.raises(KinematicsError):
            kin.forward(bad)
    good = np.array([0.01, -0.005, 0.002, 0.003, -0.001, 0.004])
    independent = IndependentKinematics(preset("fifth-scale-left"))
    np.testing.assert_allclose(independent.strokes(kin.forward(good)), good, rtol=0, atol=1e-12 + 1e-14)


def test_forward_never_returns_a_wrong_pose():
    """Wild strokes (many unreachable): whatever is returned reproduces them."""
    kin = Kinematics(preset("fifth-scale-left"), (0.0, 0.0, 0.3))
    independent = IndependentKinematics(preset("fifth-scale-left"), (0.0, 0.0, 0.3))
    rng = np.random.default_rng(14)
    returned = raised = 0
    for strokes in rng.uniform(-0.3, 0.3, (400, 6)):
        try:
            pose = kin.forward(strokes)
        except KinematicsError:
            raised += 1
            continue
        returned += 1
        assert np.abs(independent.strokes(pose) - strokes).max() <= 1e-12 + 1e-14
    assert returned > 0 and raised > 0  # both branches were exercised


@pytest.mark.parametrize("method", ["forward", "inverse", "lengths", "jacobian"])
@pytest.mark.parametrize("bad", [[0, 0, math.nan, 0, 0, 0], [0, 0, 0, 0, 0, math.inf],
                                 [0, 0, 0, 0, 0], [0] * 7, "abcdef", None])
def test_bad_vectors_raise_value_error(method, bad):
    kin = Kinematics(preset("fifth-scale-left"))
    with pytest.raises(ValueError):
        getattr(kin, method)(bad)


def test_bad_arrays_raise_value_error():
    kin = Kinematics(preset("fifth-scale-left"))
    with pytest.raises(ValueError):
        kin.inverse_many([[0, 0, 0, 0, 0, math.nan]])
    with pytest.raises(ValueError):
        kin.inverse_many(np.zeros((3, 5)))
    with pytest.raises(ValueError):
        kin.forward_many(np.zeros(6))
    with pytest.raises(ValueError):
        kin.forward(np.zeros(6), guess=[math.nan] * 6)
    with pytest.raises(ValueError):
        kin.loads_to_cartesian([1, 2, 3], np.zeros(6))
    with pytest.raises(ValueError):
        Kinematics(preset("fifth-scale-left"), (0, 0, math.nan))
    with pytest.raises(ValueError):
        Kinematics(preset("fifth-scale-left"), alignment=np.diag([1.0, 1.0, -1.0]))


def test_geometry_rejects_bad_pins():
    good = preset("fifth-scale-left")
    base, platform = np.array(good.base_pins_m), np.array(good.platform_pins_m)
    stroke, force = good.stroke_limit_m, good.force_capacity_n
    coincident = platform.copy()
    coincident[2] = base[2]
    nan_pins = base.copy()
    nan_pins[0, 0] = math.nan
    for b, p in ((base, coincident), (nan_pins, platform), (base[:5], platform[:5]),
                 (base, [["a"] * 3] * 6)):
        with pytest.raises(GeometryError):
            Geometry("bad", b, p, stroke, force)
    with pytest.raises(GeometryError):
        Geometry("bad", base, platform, -stroke, force)
    with pytest.raises(GeometryError):
        good.with_initial_lengths([0.3] * 5 + [-0.1])
    with pytest.raises(GeometryError):
        preset("no-such-box")


def _corners(name: str, fraction: float):
    limit = preset(name).stroke_limit_m
    return [fraction * np.array(s) * limit for s in itertools.product((-1.0, 1.0), repeat=6)]


def _assert_cold_start_converges(name, control_point, fraction):
    independent = IndependentKinematics(preset(name), control_point)
    for strokes in _corners(name, fraction) + [np.eye(6)[j] * s * preset(name).stroke_limit_m[j]
                                               for j in range(6) for s in (-1.0, 1.0)]:
        kin = Kinematics(preset(name), control_point)  # cold: starts at zero
        pose = kin.forward(strokes)
        assert np.abs(independent.strokes(pose) - strokes).max() <= 1e-12 + 1e-14


@pytest.mark.parametrize("name, control_point", ROUND_TRIP_CASES[:5])
def test_forward_cold_start_near_stroke_limits(name, control_point):
    """All 64 corners at 95 % of the limits, and each actuator alone at ±100 %."""
    _assert_cold_start_converges(name, control_point, 0.95)


@pytest.mark.parametrize("name, control_point", [
    ("fifth-scale-left", (0.0, 0.0, 0.0)), ("full-scale-right", (0.0, 0.0, 1.5))])
def test_forward_cold_start_at_full_stroke_corners(name, control_point):
    """Far-from-zero corners need damped Newton steps from a cold start."""
    _assert_cold_start_converges(name, control_point, 1.0)


@pytest.mark.parametrize("alignment", [None, ALIGNMENT])
def test_tick_pose_is_forward_as_floats(alignment):
    kin, twin = (Kinematics(preset("fifth-scale-right"), (0.0, 0.05, 0.2), alignment=alignment)
                 for _ in range(2))
    for pose in np.random.default_rng(8).uniform(-1, 1, (50, 6)) * [0.01, 0.01, 0.005, 0.02, 0.02, 0.02]:
        strokes = kin.inverse(pose).tolist()
        ticked = kin.tick_pose(strokes)
        assert type(ticked) is list and all(type(v) is float for v in ticked)
        np.testing.assert_allclose(ticked, twin.forward(strokes), rtol=0, atol=1e-12)
        np.testing.assert_allclose(ticked, pose, rtol=0, atol=1e-9)
    with pytest.raises(ValueError):
        kin.tick_pose([0.0] * 5)


@pytest.mark.parametrize("alignment", [None, ALIGNMENT])
def test_tick_loads_are_the_exact_transform_at_the_tick_pose(alignment):
    kin = Kinematics(preset("fifth-scale-left"), (0.0, 0.0, 0.3), alignment=alignment)
    rng = np.random.default_rng(11)
    pose = np.zeros(6)
    for _ in range(300):          # small motions, so the solver keeps its J_k⁻¹ for many ticks
        pose = pose + rng.normal(0, 2e-5, 6)
        solved = kin.tick_pose(kin.inverse(pose).tolist())
        forces = rng.normal(0, 2e4, 6)
        np.testing.assert_allclose(kin.tick_loads(forces.tolist()), kin.loads_to_cartesian(forces, solved),
                                   rtol=1e-12, atol=1e-9)
