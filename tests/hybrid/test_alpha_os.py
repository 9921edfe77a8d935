"""Alpha-OS with the I-modification (report Eqs. 2.3-2.15), numerically verified.

Linear SDOF and MDOF systems against their closed-form responses (MDOF by modal
superposition) and against OpenSees's ``AlphaOS`` (``integrator('AlphaOS', 1 + α)``);
period elongation and numerical damping for Δt/T up to 0.2; a softening SDOF
whose tangent falls below K^I, against a fine-step reference.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import eigh

from backend.hybrid.alpha_os import AlphaOS, IntegratorError, newmark_parameters
from backend.hybrid.ground_motion import read_at2
from backend.hybrid.linear import natural_frequencies, rayleigh_damping

EL_CENTRO = Path(__file__).resolve().parents[2] / "examples/ground-motions/ImperialValley1940_ElCentroArray9_180.AT2"
ALPHAS = (0.0, -0.1, -0.3)


def integrate(mass, damping, stiffness, dt, alpha, forces, x0=None, v0=None, restoring=None):
    """Displacements (steps + 1, n) of M·a + C·v + r(x) = f with f_i = forces[i]."""
    k = np.atleast_2d(stiffness)
    restoring = restoring or (lambda x: k @ x)
    n = k.shape[0]
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
    it = AlphaOS(mass, damping, k, dt, alpha, displacement=x0, velocity=v0,
                 restoring_force=restoring(x0), force=forces[0])
    out = [it.displacement.copy()]
    for f in forces[1:]:
        it.step(restoring, f)
        out.append(it.displacement.copy())
    return np.array(out)


def shear_building():
    """Three storeys: M (kg), K (N/m); periods 0.2-0.6 s."""
    m = np.diag([2.0e4, 2.0e4, 1.5e4])
    k1, k2, k3 = 4.0e7, 3.0e7, 2.0e7
    k = np.array([[k1 + k2, -k2, 0.0], [-k2, k2 + k3, -k3], [0.0, -k3, k3]])
    return m, k


# ---- closed form --------------------------------------------------------------------------
def test_sdof_free_vibration_matches_the_damped_closed_form():
    m, k, zeta, x0, v0 = 1.0, (2 * math.pi) ** 2, 0.05, 0.01, 0.02   # T = 1 s
    w = math.sqrt(k / m)
    wd = w * math.sqrt(1 - zeta ** 2)
    dt, steps = 0.001, 3000
    t = np.arange(steps + 1) * dt
    for alpha in ALPHAS:
        x = integrate([[m]], [[2 * zeta * m * w]], [[k]], dt, alpha, np.zeros((steps + 1, 1)),
                      x0=[x0], v0=[v0])[:, 0]
        exact = np.exp(-zeta * w * t) * (x0 * np.cos(wd * t) + (v0 + zeta * w * x0) / wd * np.sin(wd * t))
        # numerical damping ≤ 2e-5 and period error ≤ 5e-5 at Δt/T = 0.001 (see below)
        assert np.max(np.abs(x - exact)) < 2e-3 * np.max(np.abs(exact)), alpha


def test_sdof_harmonic_load_matches_the_closed_form_from_rest():
    """p₀·sin(ω̄t) on a damped SDOF at rest: steady state plus transient (Chopra Eq. 3.2.3)."""
    m, k, zeta, p0 = 100.0, 4.0e5, 0.02, 1.0e3
    w = math.sqrt(k / m)
    wd = w * math.sqrt(1 - zeta ** 2)
    wf = 0.7 * w
    r = wf / w
    xst = p0 / k
    denominator = (1 - r * r) ** 2 + (2 * zeta * r) ** 2
    c, d = xst * (1 - r * r) / denominator, -xst * 2 * zeta * r / denominator
    a = -d
    b = (zeta * w * a - wf * c) / wd
    dt = 2 * math.pi / w / 1000
    steps = 6000
    t = np.arange(steps + 1) * dt
    exact = np.exp(-zeta * w * t) * (a * np.cos(wd * t) + b * np.sin(wd * t)) + c * np.sin(wf * t) + d * np.cos(wf * t)
    for alpha in ALPHAS:
        x = integrate([[m]], [[2 * zeta * m * w]], [[k]], dt, alpha, (p0 * np.sin(wf * t))[:, None])[:, 0]
        assert np.max(np.abs(x - exact)) < 2e-3 * np.max(np.abs(exact)), alpha


def modal_step_response(m, k, c_ratios, force, t):
    """x(t) of M·a + C·v + K·x = F (a step at t = 0, from rest) by modal superposition,
    each mode q̈ + 2ζω·q̇ + ω²·q = φᵀF with mass-normalised φ."""
    w2, phi = eigh(k, m)
    x = np.zeros((len(t), len(force)))
    for i, (wi2, zeta) in enumerate(zip(w2, c_ratios)):
        w = math.sqrt(wi2)
        wd = w * math.sqrt(1 - zeta ** 2)
        decay = np.exp(-zeta * w * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta ** 2) * np.sin(wd * t))
        q = phi[:, i] @ force / wi2 * (1 - decay)
        x += np.outer(q, phi[:, i])
    return x


def test_mdof_step_load_matches_modal_superposition():
    m, k = shear_building()
    c = rayleigh_damping(m, k, (0.05, 0.05), modes=(1, 3))
    w = natural_frequencies(m, k)
    _, phi = eigh(k, m)
    ratios = [phi[:, i] @ c @ phi[:, i] / (2 * w[i]) for i in range(3)]
    assert ratios[0] == pytest.approx(0.05) and ratios[2] == pytest.approx(0.05)
    force = np.array([1.0e5, -5.0e4, 2.0e5])
    dt = 2 * math.pi / w[-1] / 400
    steps = int(1.5 / dt)
    t = np.arange(steps + 1) * dt
    exact = modal_step_response(m, k, ratios, force, t)
    for alpha in ALPHAS:
        x = integrate(m, c, k, dt, alpha, np.tile(force, (steps + 1, 1)))
        assert np.max(np.abs(x - exact)) < 3e-3 * np.max(np.abs(exact)), alpha


def test_mdof_free_vibration_matches_modal_superposition():
    m, k = shear_building()
    w2, phi = eigh(k, m)
    w = np.sqrt(w2)
    x0 = np.array([0.01, 0.02, 0.03])
    q0 = phi.T @ m @ x0
    dt = 2 * math.pi / w[-1] / 400
    steps = int(1.2 / dt)
    t = np.arange(steps + 1) * dt
    exact = np.cos(np.outer(t, w)) * q0 @ phi.T
    for alpha in ALPHAS:
        x = integrate(m, np.zeros((3, 3)), k, dt, alpha, np.zeros((steps + 1, 3)), x0=x0)
        assert np.max(np.abs(x - exact)) < 3e-3 * np.max(np.abs(exact)), alpha


# ---- OpenSees --------------------------------------------------------------------------------
def opensees_alpha_os(m, k, c_coefficients, ground_m_s2, dt, alpha):
    """The same shear model in OpenSees: zero-length springs, ``AlphaOS`` with 1 + α,
    ``algorithm Linear``, Rayleigh C = a₀·M + a₁·K, uniform excitation; floor displacements."""
    ops = pytest.importorskip("openseespy.opensees", reason="openseespy does not import "
                              "(pip install openseespy; it needs libblas3/liblapack3)")
    n = m.shape[0]
    ops.wipe()
    ops.model("basic", "-ndm", 1, "-ndf", 1)
    ops.node(0, 0.0)
    ops.fix(0, 1)
    for i in range(1, n + 1):
        ops.node(i, 0.0)
        ops.mass(i, float(m[i - 1, i - 1]))
    springs = [k[i, i] + sum(k[i, j] for j in range(n) if j != i) for i in range(n)]  # to the ground
    tag = 1
    for i in range(n):
        for j in range(i + 1, n):
            if k[i, j] != 0.0:
                ops.uniaxialMaterial("Elastic", tag, float(-k[i, j]))
                ops.element("zeroLength", tag, i + 1, j + 1, "-mat", tag, "-dir", 1, "-doRayleigh", 1)
                tag += 1
        if abs(springs[i]) > 1e-6 * abs(k[i, i]):
            ops.uniaxialMaterial("Elastic", tag, float(springs[i]))
            ops.element("zeroLength", tag, 0, i + 1, "-mat", tag, "-dir", 1, "-doRayleigh", 1)
            tag += 1
    ops.rayleigh(float(c_coefficients[0]), 0.0, float(c_coefficients[1]), 0.0)
    ops.timeSeries("Path", 1, "-dt", dt, "-values", *[float(v) for v in ground_m_s2])
    ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
    ops.constraints("Plain")
    ops.numberer("Plain")
    ops.system("FullGeneral")
    ops.algorithm("Linear")
    ops.integrator("AlphaOS", 1.0 + alpha)
    ops.analysis("Transient")
    out = [np.zeros(n)]
    for _ in range(len(ground_m_s2) - 1):
        assert ops.analyze(1, dt) == 0
        out.append(np.array([ops.nodeDisp(i, 1) for i in range(1, n + 1)]))
    ops.wipe()
    return np.array(out)


@pytest.mark.parametrize("alpha", [-0.1, -1.0 / 3.0])
def test_mdof_el_centro_matches_opensees_alpha_os(alpha):
    """El Centro 180 (from rest: a zero sample first, as OpenSees starts with a = 0) on the
    shear building with 5 % Rayleigh damping: the same history as OpenSees to round-off."""
    m, k = shear_building()
    w = natural_frequencies(m, k)
    a0a1 = np.linalg.solve([[1 / (2 * w[0]), w[0] / 2], [1 / (2 * w[2]), w[2] / 2]], [0.05, 0.05])
    c = a0a1[0] * m + a0a1[1] * k
    ground = np.concatenate(([0.0], read_at2(EL_CENTRO).acceleration_m_s2[:1500]))
    dt = 0.01
    expected = opensees_alpha_os(m, k, a0a1, ground, dt, alpha)
    forces = -np.outer(ground, m @ np.ones(3))
    x = integrate(m, c, k, dt, alpha, forces)
    assert np.max(np.abs(x - expected)) < 1e-9 * np.max(np.abs(expected))


def test_sdof_matches_opensees_alpha_os():
    """The sdof-elastic example (6333 kg, 1.0e6 N/m, 5 % damping, α = −0.1) on El Centro."""
    m, k = np.array([[6333.0]]), np.array([[1.0e6]])
    w = math.sqrt(k[0, 0] / m[0, 0])
    ground = np.concatenate(([0.0], read_at2(EL_CENTRO).acceleration_m_s2[:2000]))
    expected = opensees_alpha_os(m, k, (2 * 0.05 * w, 0.0), ground, 0.01, -0.1)
    x = integrate(m, 2 * 0.05 * w * m, k, 0.01, -0.1, -np.outer(ground, m @ np.ones(1)))
    assert np.max(np.abs(x - expected)) < 1e-9 * np.max(np.abs(expected))


# ---- period elongation and numerical damping -----------------------------------------------
def amplification_matrix(omega_dt, alpha):
    """The HHT α-method's amplification matrix for an undamped SDOF, state
    (x, Δt·v, Δt²·a) (Hilber, Hughes & Taylor 1977; Hughes 1987 §9.3)."""
    beta, gamma = newmark_parameters(alpha)
    w2 = omega_dt ** 2
    d = 1 + (1 + alpha) * beta * w2
    return np.array([
        [1 + alpha * beta * w2, 1, 0.5 - beta],
        [-gamma * w2, 1 - (1 + alpha) * (gamma - beta) * w2, 1 - gamma - (1 + alpha) * (gamma / 2 - beta) * w2],
        [-w2, -(1 + alpha) * w2, -(1 + alpha) * (0.5 - beta) * w2]]) / d


def spectral_properties(root):
    """(Ω̄, ξ̄) of a principal root λ = exp(Ω̄·(−ξ̄ ± i)); T̄/T = Ω/Ω̄."""
    omega_bar = abs(np.angle(root))
    return omega_bar, -math.log(abs(root)) / omega_bar


def measured_properties(x):
    """Ω̄ and ξ̄ from a free-vibration history: once the spurious root has died out,
    x_{n+1} = p·x_n + q·x_{n−1} exactly, with λ the roots of z² − p·z − q."""
    a = np.column_stack([x[1:-1], x[:-2]])
    p, q = np.linalg.lstsq(a, x[2:], rcond=None)[0]
    roots = np.roots([1.0, -p, -q])
    return spectral_properties(roots[np.argmax(np.abs(roots.imag))])


@pytest.mark.parametrize("alpha", ALPHAS)
def test_period_elongation_and_numerical_damping_follow_the_published_behaviour(alpha):
    """Free vibration, T = 1 s, Δt/T = 0.01 … 0.2: the period and damping measured from
    the response are those of the HHT α-method as published (Hilber, Hughes & Taylor
    1977, Earthquake Eng. Struct. Dyn. 5, 283-292: ξ̄ and (T̄ − T)/T against Δt/T are the
    principal eigenvalues λ = exp(Ω̄(−ξ̄ ± i)) of its amplification matrix; α = 0 is the
    trapezoidal rule, T̄/T = Ω/(2·arctan(Ω/2)) with ξ̄ = 0). Their curves' shape: ξ̄ ≥ 0
    growing with Δt/T and with |α|, period elongation growing too, ξ̄ < 2 % and
    (T̄ − T)/T < 17 % at Δt/T = 0.2 for α ≥ −0.3."""
    w = 2 * math.pi
    previous = (0.0, -1.0)
    for ratio in (0.01, 0.05, 0.1, 0.15, 0.2):
        dt = ratio
        steps = 400
        x = integrate([[1.0]], [[0.0]], [[w * w]], dt, alpha, np.zeros((steps + 1, 1)), x0=[1.0])[100:, 0]
        omega_bar, xi = measured_properties(x)
        elongation = w * dt / omega_bar - 1
        lam = np.linalg.eigvals(amplification_matrix(w * dt, alpha))
        omega_pub, xi_pub = spectral_properties(lam[np.argmax(np.abs(lam.imag))])
        assert omega_bar == pytest.approx(omega_pub, rel=1e-7)
        assert xi == pytest.approx(xi_pub, abs=1e-8)
        if alpha == 0.0:
            assert elongation == pytest.approx(w * dt / (2 * math.atan(w * dt / 2)) - 1, rel=1e-6)
            assert abs(xi) < 1e-8
        assert xi >= previous[1] - 1e-12 and elongation > previous[0]
        assert xi < 0.02 and elongation < 0.17
        previous = (elongation, xi)


def test_numerical_damping_grows_with_alpha():
    w, dt = 2 * math.pi, 0.1
    xis = []
    for alpha in (0.0, -0.1, -0.2, -0.3):
        x = integrate([[1.0]], [[0.0]], [[w * w]], dt, alpha, np.zeros((301, 1)), x0=[1.0])[100:, 0]
        xis.append(measured_properties(x)[1])
    assert all(b > a for a, b in zip(xis, xis[1:]))


# ---- the I-modification on a softening structure -------------------------------------------
def softening(k0, fy):
    """r = F_y·tanh(k₀·x/F_y): tangent k₀ at 0, falling toward 0 (N, m)."""
    return lambda x: fy * np.tanh(k0 * x / fy)


def pulse(t):
    """Five cycles of 0.5 g at 1.25 Hz, then nothing (m/s²)."""
    return np.where(t < 4.0, 0.5 * 9.80665 * np.sin(2 * math.pi * t / 0.8), 0.0)


def softening_reference(m, c, k0, fy, t_end):
    """The same SDOF by an adaptive Runge-Kutta at 1e-10 relative tolerance."""
    r = softening(k0, fy)

    def rhs(t, y):
        return [y[1], (-m * pulse(np.array(t)) - c * y[1] - r(y[0])) / m]

    return solve_ivp(rhs, (0.0, t_end), [0.0, 0.0], method="DOP853", rtol=1e-10, atol=1e-12,
                     dense_output=True, max_step=0.01).sol


def test_softening_sdof_with_initial_stiffness_matches_a_fine_reference_and_stays_stable():
    """K^I = k₀ while the tangent falls to a tenth of it: Δt/T = 0.02 tracks the reference
    within 2 % of the peak, and Δt/T = 0.2 stays bounded (no growth after the pulse)."""
    m, k0, fy = 6333.0, 1.0e6, 1.0e4                 # T = 0.5 s, yield near 10 mm
    c = 2 * 0.02 * math.sqrt(k0 * m)
    t_end = 8.0
    reference = softening_reference(m, c, k0, fy, t_end)
    for dt, tolerance in ((0.01, 0.02), (0.002, 0.002)):
        steps = int(round(t_end / dt))
        t = np.arange(steps + 1) * dt
        x = integrate([[m]], [[c]], [[k0]], dt, -0.1, (-m * pulse(t))[:, None],
                      restoring=softening(k0, fy))[:, 0]
        exact = reference(t)[0]
        assert np.max(np.abs(exact)) > 5 * fy / k0          # well past the softening knee
        assert np.max(np.abs(x - exact)) < tolerance * np.max(np.abs(exact)), dt
    dt = 0.1
    t = np.arange(int(40 / dt) + 1) * dt
    x = integrate([[m]], [[0.0]], [[k0]], dt, -0.1, (-m * pulse(t))[:, None], restoring=softening(k0, fy))[:, 0]
    after = x[t > 4.0]
    assert np.all(np.isfinite(x)) and np.max(np.abs(after[-100:])) <= np.max(np.abs(after[:100])) + 1e-12


# ---- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.01, -0.34, math.nan])
def test_alpha_outside_the_stable_range_is_refused(alpha):
    with pytest.raises(IntegratorError, match="alpha"):
        AlphaOS([[1.0]], [[0.0]], [[1.0]], 0.01, alpha)


def test_wrong_sizes_and_bad_steps_are_refused():
    with pytest.raises(IntegratorError, match="damping"):
        AlphaOS(np.eye(2), np.eye(3), np.eye(2), 0.01, -0.1)
    with pytest.raises(IntegratorError, match="dt_s"):
        AlphaOS(np.eye(2), np.eye(2), np.eye(2), 0.0, -0.1)
    it = AlphaOS(np.eye(2), np.zeros((2, 2)), np.eye(2), 0.01, -0.1)
    with pytest.raises(IntegratorError, match="predictor_force"):
        it.correct([1.0, math.inf], [0.0, 0.0])
    assert np.all(it.displacement == 0.0)
