"""Specimen models of the simulated box (DESIGN §5; report §5.3.3, App. B).

Tolerances, and why:

* Linear closed forms rtol 1e-12: same formulas, only rounding differs.
* Small amplitude vs ``elastic_stiffness() @ u`` rtol 1 %: below cracking / slip
  every element is elastic, so the only difference is the second-order geometric
  coupling, at most 0.6·x²/(L·z) ≈ 0.2 % (of Fz) for the motion used, 5× below.
* Jacobian symmetry 1e-5 of √(Kii·Kjj): in the elastic range the loads derive
  from a smooth potential; central differences with h ≤ 1e-7 err by ~h²/L² ≈
  1e-13 (truncation) and ~eps·|F|/(h·K) ≈ 1e-8 (round-off).
* Isotropy rtol 1e-9: the circular pier is exactly isotropic in the model, so
  only rounding may differ between directions.
* Axial load control to 0.01 N: Fz is linear in z at fixed state, so one Newton
  step with kz reaches it; 0.01 N is far below the effects tested (≥ 10 N).
* Thresholds on yielding, degradation, pinching and shortening are qualitative
  (report Figs. 5.11, 5.13, 5.14) with margins noted where they are used.

The cost of ``respond()`` (budget 10 µs, DESIGN §10) is a figure of
``lbcb-om bench --only specimens``, not asserted here: a shared machine's
wall clock is no unit-test property.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.simulation.specimens import (BoltedAngleColumn, LinearBeamColumn,
                                                 NullSpecimen, RCPier, Specimen,
                                                 make_specimen)

KINDS = ["none", "linear-beam-column", "rc-pier", "bolted-angle-column"]
NONLINEAR = ["rc-pier", "bolted-angle-column"]
MM = 1e-3


def hold_fz(spec, u, fz):
    """Inner axial load-control loop: adjust z until Fz = fz, then commit."""
    u = np.array(u, dtype=float)
    kz = spec.elastic_stiffness()[2, 2]
    for _ in range(20):
        err = fz - spec.peek(u)[2]
        if abs(err) < 0.01:
            break
        u[2] += err / kz
    return u, spec.respond(u)


def cycles(amplitudes, step=0.02 * MM):
    """Lateral history 0 → +A → −A → 0 for each amplitude (m), in ``step`` increments."""
    out = []
    for a in amplitudes:
        n = max(2, int(round(a / step)))
        out += [np.linspace(0, a, n, endpoint=False), np.linspace(a, -a, 2 * n, endpoint=False),
                np.linspace(-a, 0, n, endpoint=False)]
    return np.concatenate(out + [[0.0]])


def run(spec, drifts, direction=(1.0, 0.0), fz=0.0, dof=None):
    """Drive ``drifts`` along a lateral direction (or along ``dof``), rotations 0.

    The axial force is held at ``fz`` by :func:`hold_fz` (the report's tests,
    §5.3.3), or with ``fz=None`` z is held at 0. Returns the (n, 6) poses and
    (n, 6) loads."""
    poses, loads, z = [], [], 0.0
    for d in drifts:
        u = np.zeros(6)
        if dof is None:
            u[0], u[1] = d * direction[0], d * direction[1]
        else:
            u[dof] = d
        u[2] = z
        if fz is None:
            f = spec.respond(u)
        else:
            u, f = hold_fz(spec, u, fz)
            z = u[2]
        poses.append(u)
        loads.append(f)
    return np.array(poses), np.array(loads)


def cycle_ends(xs):
    """Indices where a cycle of :func:`cycles` ends (back at 0 from below)."""
    return [i for i in np.flatnonzero(xs == 0.0) if i > 0 and xs[i - 1] < 0]


def loop_energy(x, f):
    """∮ F dx by the trapezoid rule (J)."""
    return float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x)))


# ---- interface, linear and null specimens ------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_make_specimen_builds_every_kind(kind):
    spec = make_specimen(kind)
    assert isinstance(spec, Specimen)
    assert spec.name == kind
    assert spec.elastic_stiffness().shape == (6, 6)
    loads = spec.respond(np.zeros(6))
    assert loads.shape == (6,) and np.all(loads == 0.0)


def test_null_specimen_has_no_stiffness_and_no_loads():
    spec = make_specimen("none")
    assert isinstance(spec, NullSpecimen)
    assert np.all(spec.elastic_stiffness() == 0.0)
    assert np.all(spec.respond(np.array([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])) == 0.0)


def test_linear_stiffness_matches_closed_form_and_is_spd():
    spec = LinearBeamColumn()
    p, k = spec.params, spec.elastic_stiffness()
    eiy, eix, L = p.E * p.Iy, p.E * p.Ix, p.L
    expected = np.zeros((6, 6))
    expected[np.ix_([0, 4], [0, 4])] = eiy / L**3 * np.array([[12, 6 * L], [6 * L, 4 * L**2]])
    expected[np.ix_([1, 3], [1, 3])] = eix / L**3 * np.array([[12, -6 * L], [-6 * L, 4 * L**2]])
    expected[2, 2], expected[5, 5] = p.E * p.A / L, p.G * p.J / L
    np.testing.assert_allclose(k, expected, rtol=1e-12, atol=0)
    np.testing.assert_array_equal(k, k.T)
    assert np.linalg.eigvalsh(k).min() > 0
    # default section: 1-3 kN/mm per lateral direction (a few kN for a few mm)
    assert 1e6 <= k[0, 0] <= 3e6 and 1e6 <= k[1, 1] <= 3e6


def test_linear_flexibility_matches_cantilever_geometry():
    """Tip force on the column clamped at z = L, top rotation free: x(ξ) =
    F·ξ²(3L − ξ)/(6EI) with ξ = L − z the height above the base, so the top
    deflects L³/(3EI) and tilts dx/dz = −dx/dξ = −FL²/(2EI). With dx/dz = ry and
    dy/dz = −rx this is ry = −FL²/(2EI) for Fx and rx = +FL²/(2EI) for Fy."""
    spec = LinearBeamColumn()
    p = spec.params
    flex = np.linalg.inv(spec.elastic_stiffness())
    L, h = p.L, 1e-6
    for col, ei, tilt_dof, tilt_sign in ((0, p.E * p.Iy, 4, 1.0), (1, p.E * p.Ix, 3, -1.0)):
        w = lambda xi: xi**2 * (3 * L - xi) / (6 * ei)       # deflection per unit force
        slope_dz = -(w(L) - w(L - h)) / h                      # dw/dz at the top, z = 0
        assert flex[col, col] == pytest.approx(w(L), rel=1e-12)
        # one-sided difference: truncation h/L ≈ 2e-6, hence rel 1e-5
        assert flex[tilt_dof, col] == pytest.approx(tilt_sign * slope_dz, rel=1e-5)
    assert flex[2, 2] == pytest.approx(L / (p.E * p.A), rel=1e-12)


def test_linear_respond_and_peek_are_k_u():
    spec = LinearBeamColumn()
    u = np.array([1.0, -0.5, 0.1, 2e-3, -1e-3, 5e-3]) * MM
    np.testing.assert_allclose(spec.respond(u), spec.elastic_stiffness() @ u, rtol=1e-12)
    np.testing.assert_array_equal(spec.peek(u), spec.respond(u))


# ---- nonlinear columns: elastic limit, energy, state handling -------------------------------
@pytest.mark.parametrize("kind", NONLINEAR)
def test_small_amplitude_matches_elastic_stiffness(kind):
    spec = make_specimen(kind)
    k = spec.elastic_stiffness()
    np.testing.assert_array_equal(k, k.T)
    assert np.linalg.eigvalsh(k).min() > 0
    u = np.array([0.04 * MM, -0.03 * MM, 0.002 * MM, 2e-5, 1e-4, 1e-4])
    for scale in (0.25, 0.5, 1.0, -1.0):
        ku = k @ (scale * u)
        got = spec.respond(scale * u)
        np.testing.assert_allclose(got, ku, rtol=0.01, atol=1e-3 * np.abs(ku).max())


@pytest.mark.parametrize("kind", NONLINEAR)
def test_tangent_is_symmetric_under_axial_load(kind):
    """Energy consistency incl. P-Δ: the numerical tangent about a compressed,
    slightly drifted state is symmetric, and Kxx drops by Fz·6/(5L)."""
    spec = make_specimen(kind)
    u0, f0 = hold_fz(spec, [0.02 * MM, 0.01 * MM, 0, 1e-5, -1e-5, 0], 1000.0)
    steps = np.array([1e-8, 1e-8, 1e-9, 1e-7, 1e-7, 1e-7])
    jac = np.empty((6, 6))
    for j, h in enumerate(steps):
        e = np.zeros(6)
        e[j] = h
        jac[:, j] = (spec.peek(u0 + e) - spec.peek(u0 - e)) / (2 * h)
    scale = np.sqrt(np.outer(np.diag(jac), np.diag(jac)))
    assert np.abs(jac - jac.T).max() <= 1e-5 * scale.max()
    assert np.all(np.abs(jac - jac.T) <= 1e-5 * scale)
    L = 2 * spec.elastic_stiffness()[0, 4] / spec.elastic_stiffness()[0, 0]
    drop = spec.elastic_stiffness()[0, 0] - jac[0, 0]
    assert drop == pytest.approx(f0[2] * 1.2 / L, rel=0.01)


@pytest.mark.parametrize("kind", NONLINEAR)
def test_peek_does_not_change_state(kind):
    a, b = make_specimen(kind), make_specimen(kind)
    xs = cycles([2 * MM, 6 * MM], step=0.1 * MM)
    for i, x in enumerate(xs):
        u = np.array([x, 0.3 * x, 0.001 * MM, 0, 0, 0.02 * x / MM])
        probe = u + np.array([3 * MM, -2 * MM, 0.01 * MM, 1e-3, -1e-3, 0.05]) * (i % 3 - 1)
        trial = a.peek(u)
        a.peek(probe)
        np.testing.assert_array_equal(a.respond(u), trial)
        np.testing.assert_array_equal(b.respond(u), trial)


@pytest.mark.parametrize("kind", NONLINEAR)
def test_reset_restores_virgin_state(kind):
    spec, fresh = make_specimen(kind), make_specimen(kind)
    run(spec, cycles([3 * MM, 8 * MM], step=0.1 * MM), fz=2000.0)
    run(spec, cycles([0.05]), dof=5)
    assert spec.axial_shortening > 0
    spec.reset()
    assert spec.axial_shortening == 0.0
    xs = cycles([4 * MM], step=0.1 * MM)
    np.testing.assert_array_equal(run(spec, xs)[1], run(fresh, xs)[1])


# ---- RC pier lateral behaviour (Fig. 5.13) -------------------------------------------------------
def test_rc_backbone_yield_capacity_and_softening():
    spec = RCPier()
    xs = np.linspace(0, 0.07 * 0.305, 1068)                 # monotonic push to 7 % drift
    fx = run(spec, xs)[1][:, 0]
    at = lambda d: np.interp(d, xs, fx)
    peak = fx.max()
    assert 3e3 <= peak <= 5e3                                  # ~3-5 kN capacity
    assert peak < 8.9e3 and peak < 4.45e3                      # Table 3.1: X pair, and Y alone
    assert at(0.6 * MM) < 0.8 * peak < at(1.5 * MM)            # yield near 1-1.5 mm
    assert xs[np.argmax(fx)] < 0.01 * 0.305                   # peak soon after yield
    assert fx[-1] < 0.8 * peak                       # softened beyond 5 %


def test_rc_cyclic_loop_yields_dissipates_and_degrades():
    spec = RCPier()
    amp = 5 * MM
    xs = cycles([amp] * 3)
    fx = run(spec, xs)[1][:, 0]
    n = (len(xs) - 1) // 3                                     # samples per cycle
    k0 = spec.elastic_stiffness()[0, 0]
    peaks = [fx[i * n:(i + 1) * n].max() for i in range(3)]
    assert peaks[0] / amp < 0.5 * k0                           # secant at 5 mm < 50 % elastic
    for i in range(3):
        seg = slice(i * n, (i + 1) * n + 1)
        energy = loop_energy(xs[seg], fx[seg])
        # positive and a real share (≥ 10 %) of the elastic-plastic rectangle 4·F·A
        assert energy > 0.1 * 4 * peaks[i] * amp
    # closed: a cycle ends where the next starts, and a second loop retraces the
    # first to within 10 % of the peak force (degradation only)
    assert abs(fx[2 * n] - fx[n]) < 0.1 * peaks[0]
    assert peaks[0] > peaks[1] > peaks[2]
    assert peaks[2] < 0.97 * peaks[0]                          # ≥ 3 % loss in two repeats


def test_rc_is_isotropic_in_the_horizontal_plane():
    xs = np.arange(0, 5 * MM + 1e-12, 0.02 * MM)
    results = []
    for angle in (0.0, 45.0, 90.0):
        c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        loads = run(RCPier(), xs, direction=(c, s), fz=0.0)[1]
        f = loads[:, :2]
        results.append(np.hypot(f[:, 0], f[:, 1]))
        # force along the push, and the overturning moments M = ±F·L/2 follow it
        np.testing.assert_allclose(f[-1] @ [-s, c], 0.0, atol=1e-9 * results[-1][-1])
        assert loads[-1, 4] == pytest.approx(0.1525 * f[-1, 0], rel=1e-9, abs=1e-9)
        assert loads[-1, 3] == pytest.approx(-0.1525 * f[-1, 1], rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(results[1], results[0], rtol=1e-9)
    np.testing.assert_allclose(results[2], results[0], rtol=1e-9)


def test_lateral_directions_are_coupled():
    """Once x has yielded, the force vector sits on the (circular) strength
    surface, so a y push meets a much softer response than in a virgin pier."""
    ys = np.arange(0, 1 * MM + 1e-12, 0.02 * MM)
    virgin = run(RCPier(), ys, direction=(0, 1))[1][-1, 1]
    spec = RCPier()
    run(spec, np.arange(0, 5 * MM + 1e-12, 0.02 * MM))
    u = np.array([5 * MM, 0, 0, 0, 0, 0])
    for y in ys:
        u[1] = y
        u, f = hold_fz(spec, u, 0.0)
    assert f[1] < 0.5 * virgin
    assert np.hypot(f[0], f[1]) < 1.05 * spec.params.lateral_strength


def test_bolted_angle_column_is_more_pinched_than_rc():
    """Pinching index 1 − F(x = 0 on reloading) / F_peak, second cycle at about
    4× the yield drift of each specimen (0 for a pinch-free elastic-plastic loop
    beyond reverse yield, → 1 for pure slip)."""
    def pinching(spec, amp):
        xs = cycles([amp, amp])
        fx = run(spec, xs)[1][:, 0]
        n = (len(xs) - 1) // 2
        second = fx[n:]
        return 1.0 - second[-1] / second.max()               # back at x = 0 from −A
    rc, bolted = pinching(RCPier(), 5 * MM), pinching(BoltedAngleColumn(), 12 * MM)
    assert 0.2 < rc < 0.9 and 0.2 < bolted < 0.95
    assert bolted > rc + 0.15


def test_p_delta_lowers_lateral_force():
    """Same lateral history, compression 4448 N vs none: the hysteresis is the
    same, so the force difference is exactly the geometric term Fz·(6/5)·x/L."""
    xs = np.arange(0, 3 * MM + 1e-12, 0.02 * MM)
    free = run(RCPier(), xs, fz=0.0)[1]
    loaded = run(RCPier(), xs, fz=4448.0)[1]
    assert loaded[-1, 0] < free[-1, 0]
    assert free[-1, 0] - loaded[-1, 0] == pytest.approx(loaded[-1, 2] * 1.2 * xs[-1] / 0.305,
                                                        rel=1e-4)


def test_axial_coupling_with_z_held_and_tension_yield():
    """z held at 0 (displacement control): the chord shortening ½ΔᵀGΔ = 0.6·x²/L
    pulls the column, Fz = −kz·0.6·x²/L, until the tension capacity, past which
    it elongates plastically (report §8.3.3: why the axial force is controlled)."""
    spec = RCPier()
    kz, cap, L = spec.elastic_stiffness()[2, 2], spec.params.tension_capacity, 0.305
    xs = np.arange(0, 32 * MM + 1e-12, 0.05 * MM)
    fz = run(spec, xs, fz=None)[1][:, 2]
    small = xs < 20 * MM                                    # below the cap (~26 mm)
    np.testing.assert_allclose(fz[small], -kz * 0.6 * xs[small] ** 2 / L, rtol=1e-9, atol=1e-6)
    assert fz.min() == pytest.approx(-cap, rel=1e-12)
    assert spec.axial_shortening < 0                        # plastic elongation


@pytest.mark.parametrize("kind, fz, amps_mm", [
    ("rc-pier", 4448.0, [2, 3, 4, 6, 8, 10]),
    ("bolted-angle-column", 1350.0, [2, 4, 6, 8, 10, 12]),
])
def test_axial_shortening_grows_with_cycles_under_constant_load(kind, fz, amps_mm):
    spec = make_specimen(kind)
    xs = cycles([a * MM for a in amps_mm], step=0.05 * MM)
    poses, loads = run(spec, xs, fz=fz)
    np.testing.assert_allclose(loads[:, 2], fz, atol=0.01)
    z_end = poses[cycle_ends(xs), 2]                       # back at zero drift
    assert np.all(np.diff(z_end) > 0)                      # grows every cycle
    assert z_end[-1] - z_end[0] > 0.01 * MM                # by a measurable amount
    # without compression the free length does not shrink (|Fz| ≤ 0.01 N from
    # the load control bounds it to ~1e-14 m here)
    spec.reset()
    poses, _ = run(spec, xs, fz=0.0)
    assert abs(spec.axial_shortening) < 1e-12
    assert abs(poses[-1, 2]) < 1e-9


def test_rc_torsion_is_nonlinear_with_degradation():
    """Torsion test of §5.3.3: twist cycles to a few degrees under 2224 N."""
    spec = RCPier()
    kt = spec.elastic_stiffness()[5, 5]
    amp = math.radians(3.0)
    rz = cycles([math.radians(0.5), math.radians(1.5), amp, amp], step=math.radians(0.01))
    poses, loads = run(spec, rz, fz=2224.0, dof=5)
    mz = loads[:, 5]
    assert 60.0 < mz.max() < 130.0                         # near cracking, ~97 N·m
    assert mz.max() / amp < 0.3 * kt                       # secant at 3° ≪ GJ/L
    assert loop_energy(rz, mz) > 0
    ends = cycle_ends(rz)
    first, repeat = mz[ends[1]:ends[2] + 1], mz[ends[2]:ends[3] + 1]   # two cycles at 3°
    assert repeat.max() < 0.99 * first.max()                # degrades with energy
    assert poses[ends[-1], 2] > poses[ends[0], 2]           # axial shortening with twist


# ---- validation ------------------------------------------------------------------------
@pytest.mark.parametrize("kind, params, match", [
    ("steel-frame", {}, "unknown specimen kind"),
    ("rc-pier", {"heigth": 0.3}, "unknown parameter"),
    ("none", {"L": 0.3}, "unknown parameter"),
    ("rc-pier", {"height": float("nan")}, "finite"),
    ("rc-pier", {"fc": float("inf")}, "finite"),
    ("rc-pier", {"diameter": -0.06}, "> 0"),
    ("linear-beam-column", {"E": 0.0}, "> 0"),
    ("linear-beam-column", {"L": "0.457"}, "finite number"),
    ("linear-beam-column", {"L": True}, "finite number"),
    ("rc-pier", {"pinching": 1.0}, "in \\(0, 1\\)"),
    ("bolted-angle-column", {"post_yield_ratio": -0.1}, ">= 0"),
    ("rc-pier", {"softening_drift": 0.2, "failure_drift": 0.1}, "failure_drift"),
    ("rc-pier", {"first_yield_ratio": 0.6, "post_yield_ratio": 0.5}, "post_yield_ratio"),
    ("rc-pier", {"yield_drift": 0.1 * MM}, "yield_drift"),
    ("rc-pier", {"torsion_yield_rotation": 1e-4}, "torsion_yield_rotation"),
])
def test_make_specimen_rejects_bad_input(kind, params, match):
    with pytest.raises(ValueError, match=match):
        make_specimen(kind, **params)


@pytest.mark.parametrize("kind", ["linear-beam-column", *NONLINEAR])
def test_respond_rejects_bad_shape(kind):
    with pytest.raises(ValueError, match="shape"):
        make_specimen(kind).respond(np.zeros(5))


@pytest.mark.parametrize("kind", NONLINEAR)
def test_non_finite_motion_is_rejected_and_state_kept(kind):
    spec, fresh = make_specimen(kind), make_specimen(kind)
    with pytest.raises(ValueError, match="finite"):
        spec.respond(np.array([1e-3, 0, 0, 0, np.nan, 0]))
    u = np.array([2e-3, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(spec.respond(u), fresh.respond(u))


def test_params_are_frozen_and_overridable():
    spec = make_specimen("rc-pier", lateral_strength=4000, yield_drift=1.5 * MM)
    assert spec.params.lateral_strength == 4000.0
    assert isinstance(spec.params.lateral_strength, float)
    with pytest.raises(AttributeError):
        spec.params.height = 1.0
