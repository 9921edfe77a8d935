"""Specimen models at the control point of the simulated box (DESIGN §5).

Conventions: SI units (m, rad, N, N·m), DOF order ``[x, y, z, rx, ry, rz]``. The
box sits above the specimen and +z points down toward it (report §5.3.3). A
specimen is a vertical column clamped to the floor a length ``L`` below its top,
the top rigidly attached to the platform at the control point. ``u`` is the
motion of the column top (small rotations): +z is axial compression, the axis
tilts as ``dx/dz = ry``, ``dy/dz = -rx``. Loads are those the platform applies
to the specimen top (minus its reaction), so a linear spring gives ``K @ u``.

Nonlinear columns (:class:`RCPier`, :class:`BoltedAngleColumn`): per lateral
direction the tip stiffness splits exactly into the chord drift ``d = x +
ry·L/2`` (``y - rx·L/2``) carrying the shear ``12EI/L³·d`` and the hysteresis,
and an elastic uniform-bending mode ``M = EI/L·r``. The hysteresis acts on the
2-D chord-drift vector, normalised per direction by yield drift and strength,
as parallel rate-independent elements with circular yield surfaces (radial
return: small unload-reload cycles stay elastic, servo jitter dissipates
nothing): first yield (concrete cracking, origin-oriented; or bolt friction
slip, elastic-plastic), yield of rebars or angles, gap bearing (crack closure
or bolt-hole slack: no force inside a disc of slack that grows with every
inelastic excursion, hence pinching) and post-yield hardening. Strengths fall
with hysteretic energy and past a softening drift; stiffnesses fall as (peak
ductility)^-α. Axial force, P-Δ and shortening derive from one potential
``½·kz·(z - zp - ½ΔᵀGΔ)²`` (``G`` the consistent geometric stiffness of the
fixed-free beam): ``Fz = kz·(z - zp - ½ΔᵀGΔ)`` and every lateral or rotational
load gains ``-Fz·GΔ``. ``zp`` grows with dissipated energy in proportion to the
compression, so under constant ``Fz`` the measured ``z`` creeps positive cycle
after cycle (report Figs. 5.11, 5.13, 5.14); past the tension capacity the
column elongates plastically (``zp`` falls). With ``z`` held in displacement
control a lateral drift changes ``Fz`` strongly, which is why the report
controls the axial force (§8.3.3).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Protocol, runtime_checkable

import numpy as np

__all__ = [
    "Specimen", "NullSpecimen", "NullParams", "LinearBeamColumn", "LinearBeamColumnParams",
    "RCPier", "RCPierParams", "BoltedAngleColumn", "BoltedAngleColumnParams", "ParallelDamper",
    "make_specimen",
]


@runtime_checkable
class Specimen(Protocol):
    """What the simulated box needs from a specimen (SI units throughout)."""

    name: str

    def elastic_stiffness(self) -> np.ndarray:
        """(6, 6) initial tangent stiffness of the virgin specimen at ``u = 0``."""

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Advance the path-dependent state to ``u`` (6,); return the loads (6,)."""

    def peek(self, u: np.ndarray) -> np.ndarray:
        """The loads (6,) :meth:`respond` would return at ``u``; state unchanged."""

    def reset(self) -> None:
        """Return to the virgin state."""


# ---- parameters ------------------------------------------------------------------------
_RULES = {"pos": (lambda v: v > 0, "> 0"), "nonneg": (lambda v: v >= 0, ">= 0"),
          "ratio": (lambda v: 0 < v < 1, "in (0, 1)")}


def _p(default: float, rule: str = "pos"):
    return field(default=default, metadata={"rule": rule})


@dataclass(frozen=True)
class _Params:
    """Frozen parameters: every field a finite real number obeying its rule."""

    def __post_init__(self):
        for f in fields(self):
            v, where = getattr(self, f.name), f"{type(self).__name__}.{f.name}"
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
                raise ValueError(f"{where} must be a finite number, got {v!r}")
            ok, text = _RULES[f.metadata["rule"]]
            if not ok(v):
                raise ValueError(f"{where} must be {text}, got {v!r}")
            object.__setattr__(self, f.name, float(v))


@dataclass(frozen=True)
class NullParams(_Params):
    """No parameters (the ``"none"`` specimen)."""


# Default member (App. B.2, Fig. B.3): 6061-T6 I-section 50.8 × 50.8 mm, flanges
# 6.35 mm, web 4.76 mm, 457 mm tall; strong axis bending in x (two X actuators):
# 12EI/L³ = 2.97 kN/mm in x, 1.20 kN/mm in y; EA/L = 125 kN/mm; GJ/L = 571 N·m/rad.
@dataclass(frozen=True)
class LinearBeamColumnParams(_Params):
    """Welded aluminium column (report App. B.2).

    E, G : Young's and shear moduli (Pa). A : area (m²). Iy : second moment for
    bending about y, i.e. in x (m⁴). Ix : for bending about x, i.e. in y (m⁴).
    J : St-Venant torsion constant (m⁴). L : height (m).
    """

    E: float = _p(68.9e9)
    G: float = _p(26.0e9)
    A: float = _p(8.265e-4)
    Iy: float = _p(3.428e-7)
    Ix: float = _p(1.391e-7)
    J: float = _p(1.004e-8)
    L: float = _p(0.457)


@dataclass(frozen=True)
class _HysteresisParams(_Params):
    """Lateral hysteresis, degradation and axial-shortening parameters.

    first_yield_ratio : cracking / slip force over strength. pinching : share of
    the post-first-yield strength in gap bearing. post_yield_ratio : hardening
    over the secant stiffness at yield. stiffness_degradation : α of the factor
    (peak drift / yield drift)^-α. energy_degradation : hysteretic energy, in
    strength × yield drift, that halves the strength. softening_drift,
    failure_drift : chord-drift ratios d/L where softening starts (in the
    direction of the smaller yield drift) and where residual_strength, the
    floor of the strength factor, is reached. shortening_per_joule : axial
    shortening per joule dissipated (m/J) at axial_load_ref, the report's test
    compression (N), proportional to the compression. tension_capacity : axial
    yield in tension (N; RC default As·fy = 30.3 kN). The degradation and
    shortening laws apply to torsion too.
    """

    first_yield_ratio: float = _p(0.3, "ratio")
    pinching: float = _p(0.4, "ratio")
    post_yield_ratio: float = _p(0.0, "nonneg")
    stiffness_degradation: float = _p(0.4, "nonneg")
    energy_degradation: float = _p(200.0)
    softening_drift: float = _p(0.05)
    failure_drift: float = _p(0.12)
    residual_strength: float = _p(0.2, "ratio")
    shortening_per_joule: float = _p(1.0e-6, "nonneg")
    axial_load_ref: float = _p(4448.0)
    tension_capacity: float = _p(30.3e3)

    def __post_init__(self):
        super().__post_init__()
        if self.failure_drift <= self.softening_drift:
            raise ValueError(f"{type(self).__name__}: failure_drift must exceed softening_drift")
        if self.first_yield_ratio + self.post_yield_ratio >= 1.0:
            raise ValueError(f"{type(self).__name__}: first_yield_ratio + post_yield_ratio < 1")


# Strength defaults from Table B.1: 2·Mn/L with Mn ≈ As·fy·ds/π + N·D/4 = 86.7 mm²
# · 350 MPa · 47.1 mm/π + 4448 N · 61 mm/4 ≈ 523 N·m, i.e. 3.43 kN; torsional
# cracking ft·πD³/16·√(1 + σ/ft) ≈ 97 N·m under 2224 N (ft = 0.33√f'c).
@dataclass(frozen=True)
class RCPierParams(_HysteresisParams):
    """Small-scale RC pier (report App. B.1, Table B.1; tests of §5.3.3).

    height, diameter (m). fc : f'c (Pa); Ec = 4700√f'c[MPa], ν = 0.2.
    lateral_strength : peak shear in double curvature (N). yield_drift : chord
    drift at yield (m). torsion_strength (N·m), torsion_cracking_ratio,
    torsion_yield_rotation, torsion_softening_rotation, torsion_failure_rotation
    (rad): the twist backbone, built like the lateral one.
    axial_connection_stiffness : the steel end plates, bolts and test fixture in
    series with Ec·Ag/L (N/m). Without it the platform would see the concrete
    cylinder's 251 kN/mm, far stiffer than any real load train.
    """

    height: float = _p(0.305)
    diameter: float = _p(0.061)
    fc: float = _p(31.0e6)
    lateral_strength: float = _p(3.4e3)
    yield_drift: float = _p(1.2e-3)
    torsion_strength: float = _p(100.0)
    torsion_cracking_ratio: float = _p(0.5, "ratio")
    torsion_yield_rotation: float = _p(0.013)
    torsion_softening_rotation: float = _p(0.052)
    torsion_failure_rotation: float = _p(0.175)
    axial_connection_stiffness: float = _p(2.5e7)

    def __post_init__(self):
        super().__post_init__()
        if self.torsion_failure_rotation <= self.torsion_softening_rotation:
            raise ValueError("RCPierParams: torsion_failure_rotation must exceed "
                             "torsion_softening_rotation")


@dataclass(frozen=True)
class BoltedAngleColumnParams(_HysteresisParams, LinearBeamColumnParams):
    """Aluminium column with bolted-angle connections (report App. B.2).

    E, G, A, Iy, Ix, J, L : the member, as :class:`LinearBeamColumnParams`.
    fixity : flexural and torsional stiffness over the welded column's.
    axial_connection_stiffness : both connections, in series with EA/L (N/m).
    lateral_strength_x, lateral_strength_y : angle-yield shear (N).
    yield_drift : x chord drift at yield (m); y follows from the same
    secant-to-initial stiffness ratio. Torsion stays elastic.
    """

    fixity: float = _p(0.5, "ratio")
    axial_connection_stiffness: float = _p(2.5e7)
    lateral_strength_x: float = _p(2.0e3)
    lateral_strength_y: float = _p(1.0e3)
    yield_drift: float = _p(3.0e-3)
    first_yield_ratio: float = _p(0.2, "ratio")
    pinching: float = _p(0.85, "ratio")
    post_yield_ratio: float = _p(0.05, "nonneg")
    stiffness_degradation: float = _p(0.2, "nonneg")
    energy_degradation: float = _p(1000.0)
    softening_drift: float = _p(0.08)
    failure_drift: float = _p(0.2)
    residual_strength: float = _p(0.5, "ratio")
    shortening_per_joule: float = _p(2.0e-6, "nonneg")
    axial_load_ref: float = _p(1350.0)
    tension_capacity: float = _p(8.0e3)


# ---- elastic specimens ----------------------------------------------------------------------
def _beam_stiffness(kx, ky, bx, by, kz, kt, half_l):
    """6×6 tip stiffness of the fixed-free column from the chord shear stiffnesses
    kx, ky (12EI/L³), uniform-bending bx = EIx/L, by = EIy/L, axial kz, torsion kt:
    x–ry block EIy/L³·[[12, 6L], [6L, 4L²]], y–rx block EIx/L³·[[12, -6L], [-6L, 4L²]]."""
    k = np.zeros((6, 6))
    k[0, 0], k[0, 4], k[4, 4] = kx, kx * half_l, kx * half_l ** 2 + by
    k[1, 1], k[1, 3], k[3, 3] = ky, -ky * half_l, ky * half_l ** 2 + bx
    k[4, 0], k[3, 1], k[2, 2], k[5, 5] = k[0, 4], k[1, 3], kz, kt
    return k


def _as6(u) -> np.ndarray:
    u = np.asarray(u, dtype=float)
    if u.shape != (6,):
        raise ValueError(f"u must have shape (6,), got {u.shape}")
    return u


class NullSpecimen:
    """No specimen: zero stiffness (6, 6), zero loads (6,), no state."""

    name = "none"
    params_type = NullParams

    def __init__(self, **params):
        self.params = NullParams(**params)

    def elastic_stiffness(self) -> np.ndarray:
        return np.zeros((6, 6))

    def respond(self, u: np.ndarray) -> np.ndarray:
        return np.zeros(6)

    peek = respond

    def reset(self) -> None:
        pass


class LinearBeamColumn:
    """Welded aluminium column, linear elastic within the box's capacity (App. B.2).

    Keyword parameters: :class:`LinearBeamColumnParams`. Loads are ``K @ u`` with
    the symmetric positive definite fixed-free beam stiffness ``K``.
    """

    name = "linear-beam-column"
    params_type = LinearBeamColumnParams

    def __init__(self, **params):
        p = self.params = LinearBeamColumnParams(**params)
        ei_y, ei_x = p.E * p.Iy, p.E * p.Ix
        self._k = _beam_stiffness(12 * ei_y / p.L ** 3, 12 * ei_x / p.L ** 3, ei_x / p.L,
                                  ei_y / p.L, p.E * p.A / p.L, p.G * p.J / p.L, p.L / 2)

    def elastic_stiffness(self) -> np.ndarray:
        """(6, 6) stiffness (N/m, N/rad, N·m/m, N·m/rad)."""
        return self._k.copy()

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Loads (6,) = K @ u for the top motion ``u`` (6,)."""
        return self._k @ _as6(u)

    peek = respond

    def reset(self) -> None:
        pass


# ---- nonlinear columns ----------------------------------------------------------------------
def _allocate(k0_hat: float, first_ratio: float, pinching: float, post_yield: float, what: str):
    """Split a normalised backbone (initial slope ``k0_hat``, first yield at force
    ``first_ratio``, strength 1 reached at drift 1) into (k_first, f_first,
    k_yield = f_yield, k_gap = f_gap); the yield and gap elements yield at drift 1."""
    if k0_hat <= 1.0:
        raise ValueError(f"{what} must exceed strength / initial stiffness, "
                         f"it is {k0_hat:.3g} times that")
    f1 = (k0_hat - 1.0) * first_ratio / (k0_hat - first_ratio)
    rest = 1.0 - f1 - post_yield
    return k0_hat - 1.0 + f1, f1, (1.0 - pinching) * rest, pinching * rest


# State: friction-slip and yield plastic drifts (x, y), gap centre (x, y) and
# radius, lateral and torsional energy, axial shortening zp (m), peak drift,
# torsion plastic twist, peak twist; drifts and twists normalised by yield.
_VIRGIN = (0.0,) * 13


class _HystereticColumn:
    """Shared engine of :class:`RCPier` and :class:`BoltedAngleColumn` (module doc)."""

    def _setup(self, p, length, kx, ky, kz, kt, vx, vy, dyx, friction, torsion):
        """Lengths m, stiffnesses N/m or N·m/rad, strengths N; ``friction``: slip
        (True) or cracking first yield; ``torsion``: None (elastic) or (strength,
        cracking ratio, yield, softening and failure rotations)."""
        k0_hat = kx * dyx / vx
        dyy = k0_hat * vy / ky
        kc, fc, ks, kg = _allocate(k0_hat, p.first_yield_ratio, p.pinching, p.post_yield_ratio,
                                   "yield_drift")
        bx, by = ky * length ** 2 / 12, kx * length ** 2 / 12
        self._elastic = _beam_stiffness(kx, ky, bx, by, kz, kt, length / 2)
        if torsion is None:
            tq = (0.0,) * 8
        else:
            t_max, t_cr, t_y, t_s, t_f = torsion
            tkc, tfc, tks, _ = _allocate(kt * t_y / t_max, t_cr, 0.0, 0.0, "torsion_yield_rotation")
            tq = (t_max, 1.0 / t_y, tkc, tfc, tks, t_s / t_y, t_f / t_y, t_max * t_y)
        self._c = (friction, length / 2, 1.0 / dyx, 1.0 / dyy, vx, vy, kc, fc, ks, kg,
                   p.post_yield_ratio, p.stiffness_degradation, p.energy_degradation,
                   p.softening_drift * length / min(dyx, dyy),
                   p.failure_drift * length / min(dyx, dyy), p.residual_strength,
                   bx, by, kz, 1.2 / length, 2 * length / 15, 0.5 * (vx * dyx + vy * dyy),
                   p.shortening_per_joule / p.axial_load_ref, p.tension_capacity, kt) + tq
        self._state = _VIRGIN

    def elastic_stiffness(self) -> np.ndarray:
        """(6, 6) initial tangent of the virgin column at u = 0 (N/m, N/rad, ...)."""
        return self._elastic.copy()

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Advance the state to the top motion ``u`` (6,) and return the loads (6,):
        one rate-independent radial-return step from the last state, so steps
        should be small next to the yield drift (1 ms ticks are)."""
        loads, self._state = self._trial(u)
        return loads

    def peek(self, u: np.ndarray) -> np.ndarray:
        """Loads (6,) at ``u`` (6,) from the current state, which is left unchanged."""
        return self._trial(u)[0]

    def reset(self) -> None:
        """Return to the virgin state (no damage, slack or shortening)."""
        self._state = _VIRGIN

    @property
    def axial_shortening(self) -> float:
        """Irreversible axial shortening so far (m; negative after tension yield)."""
        return self._state[9]

    def _trial(self, u):
        if type(u) is not np.ndarray or u.shape != (6,):
            u = _as6(u)
        x, y, z, rx, ry, rz = u.tolist()
        if not math.isfinite(x + y + z + rx + ry + rz):
            raise ValueError(f"u must be finite, got {u}")
        (friction, hl, idx, idy, vx, vy, kc, fc, ks, kg, kh, alpha, ed, mu_s, mu_f, res,
         bx, by, kz, g1, g3, w_lat, c_short, n_t, kt,
         t_max, ity, tkc, tfc, tks, tmu_s, tmu_f, w_tor) = self._c
        pcx, pcy, psx, psy, gcx, gcy, gr, eh, eht, zp, dmax, ts, tmax = self._state

        # lateral: normalised chord drift; stiffness (kap) and strength (s) factors
        dx = (x + ry * hl) * idx
        dy = (y - rx * hl) * idy
        rad = math.sqrt(dx * dx + dy * dy)
        if rad > dmax:
            dmax = rad
        kap = dmax ** -alpha if dmax > 1.0 else 1.0
        s = ed / (ed + eh)
        if dmax > mu_s:
            s *= 1.0 - (1.0 - res) * min(1.0, (dmax - mu_s) / (mu_f - mu_s))
        if s < res:
            s = res
        de = 0.0
        if friction:   # bolt slip: elastic-plastic, radial return on a circle
            k = kap * kc
            hx, hy, lim = k * (dx - pcx), k * (dy - pcy), s * fc
            fn = math.sqrt(hx * hx + hy * hy)
            if fn > lim:
                de += lim * (fn - lim) / k
                hx, hy = hx * lim / fn, hy * lim / fn
                pcx, pcy = dx - hx / k, dy - hy / k
        else:          # cracking: origin-oriented secant, cracks close on return
            k = kc if kc * dmax <= s * fc else s * fc / dmax
            hx, hy = k * dx, k * dy
        k = kap * ks   # yield element
        fx, fy, lim = k * (dx - psx), k * (dy - psy), s * ks
        fn = math.sqrt(fx * fx + fy * fy)
        if fn > lim:
            de += lim * (fn - lim) / k
            fx, fy = fx * lim / fn, fy * lim / fn
            psx, psy = dx - fx / k, dy - fy / k
        hx += fx
        hy += fy
        # gap bearing: slack disc (centre gc, radius gr); bearing past its strength
        # moves the contact side out and keeps the far side (hole elongation)
        ex, ey = dx - gcx, dy - gcy
        rho = math.sqrt(ex * ex + ey * ey)
        if rho > gr:
            k = kap * kg
            f, lim = k * (rho - gr), s * kg
            if f > lim:
                de += lim * (f - lim) / k
                shift = 0.5 * (rho - lim / k - gr)
                gcx += shift * ex / rho
                gcy += shift * ey / rho
                gr += shift
                f = lim
            hx += f * ex / rho
            hy += f * ey / rho
        hx = (hx + s * kh * dx) * vx
        hy = (hy + s * kh * dy) * vy
        eh += de

        # torsion: elastic, or cracking + yield elements in 1-D
        det = 0.0
        if t_max == 0.0:
            mz = kt * rz
        else:
            t = rz * ity
            if abs(t) > tmax:
                tmax = abs(t)
            st = ed / (ed + eht)
            if tmax > tmu_s:
                st *= 1.0 - (1.0 - res) * min(1.0, (tmax - tmu_s) / (tmu_f - tmu_s))
            if st < res:
                st = res
            k = tkc if tkc * tmax <= st * tfc else st * tfc / tmax
            mz = k * t
            k = (tmax ** -alpha if tmax > 1.0 else 1.0) * tks
            lim = st * tks
            f = k * (t - ts)
            if abs(f) > lim:
                det = lim * (abs(f) - lim) / k
                f = math.copysign(lim, f)
                ts = t - f / k
            mz = (mz + f) * t_max
            eht += det

        # axial force with the geometric coupling GΔ per direction, then P-Δ
        gx, gry = g1 * x + 0.1 * ry, 0.1 * x + g3 * ry
        gy, grx = g1 * y - 0.1 * rx, -0.1 * y + g3 * rx
        n = kz * (z - zp - 0.5 * (x * gx + ry * gry + y * gy + rx * grx))
        if n > 0.0:
            zp += c_short * n * (de * w_lat + det * w_tor)
        elif n < -n_t:   # tension yield: plastic elongation
            zp += (n + n_t) / kz
            n = -n_t
        loads = np.array((hx - n * gx, hy - n * gy, n, bx * rx - hl * hy - n * grx,
                          by * ry + hl * hx - n * gry, mz))
        return loads, (pcx, pcy, psx, psy, gcx, gcy, gr, eh, eht, zp, dmax, ts, tmax)


class RCPier(_HystereticColumn):
    """Small-scale RC pier of Table B.1 (report App. B.1), nonlinear.

    Keyword parameters: :class:`RCPierParams`. Defaults give, uncracked and
    isotropic, 12·Ec·Ig/L³ = 7.52 kN/mm lateral, Ec·Ag/L = 251 kN/mm in series
    with a 25 kN/mm load train (22.7 kN/mm axial) and
    G·J/L = 48.6 kN·m/rad (G = Ec/2.4); cracking at 1.0 kN, 3.4 kN at 1.2 mm
    chord drift, softening from 5 % drift to 20 % strength at 12 %, pinched,
    degrading loops (Fig. 5.13); torsion cracking at 50 N·m, 100 N·m at 0.75°,
    softening from 3° (Fig. 5.14).
    """

    name = "rc-pier"
    params_type = RCPierParams

    def __init__(self, **params):
        p = self.params = RCPierParams(**params)
        ec = 4700.0 * math.sqrt(p.fc / 1e6) * 1e6
        ig = math.pi * p.diameter ** 4 / 64
        k_lat = 12 * ec * ig / p.height ** 3
        k_axial = 1.0 / (p.height / (ec * math.pi * p.diameter ** 2 / 4)
                         + 1.0 / p.axial_connection_stiffness)
        self._setup(p, p.height, k_lat, k_lat, k_axial,
                    ec / 2.4 * 2 * ig / p.height, p.lateral_strength, p.lateral_strength,
                    p.yield_drift, False,
                    (p.torsion_strength, p.torsion_cracking_ratio, p.torsion_yield_rotation,
                     p.torsion_softening_rotation, p.torsion_failure_rotation))


class BoltedAngleColumn(_HystereticColumn):
    """Aluminium column with bolted-angle connections (report App. B.2), nonlinear.

    Bolt slip and angle yielding give bilinear loops with strong pinching (report
    Fig. 5.11). Defaults: elastic lateral 1.48 kN/mm in x and 0.60 kN/mm in y
    (half the welded column), slip at 0.4 kN, angle yield 2.0 kN at 3.0 mm in x
    (1.0 kN at 3.7 mm in y), axial 20.8 kN/mm, torsion elastic 286 N·m/rad.
    Keyword parameters: :class:`BoltedAngleColumnParams`.
    """

    name = "bolted-angle-column"
    params_type = BoltedAngleColumnParams

    def __init__(self, **params):
        p = self.params = BoltedAngleColumnParams(**params)
        kx = p.fixity * 12 * p.E * p.Iy / p.L ** 3
        ky = p.fixity * 12 * p.E * p.Ix / p.L ** 3
        kz = 1.0 / (p.L / (p.E * p.A) + 1.0 / p.axial_connection_stiffness)
        self._setup(p, p.L, kx, ky, kz, p.fixity * p.G * p.J / p.L, p.lateral_strength_x,
                    p.lateral_strength_y, p.yield_drift, True, None)


# ---- rate-dependent: a damper in parallel -------------------------------------------------
class ParallelDamper:
    """A viscous damper in parallel with a specimen (``config.DamperModel``).

    Loads are the base specimen's plus, per DOF, F = c·|v|^α·sign(v), v the
    velocity of the column top ``u``, with its secant |F/v| kept at most
    ``max_damping``/max(α, 1) when that is given (the tangent dF/dv then stays
    within ``max_damping``): for α < 1 the law turns linear near rest, where its
    tangent would grow without bound, for α > 1 at high speed. The velocity
    needs the time between two calls: :meth:`respond_over` takes it,
    v = (u − u_last)/dt; the first call after construction or :meth:`reset`
    has v = 0. :meth:`respond` (no duration) advances the base and adds the
    last damper force; like :meth:`respond_over` it records ``u`` as the
    damper's last position.

    Parameters
    ----------
    base : Specimen
        The specimen beside the damper; it keeps its own state.
    damping : sequence of 6 floats
        c per DOF ``[x, y, z, rx, ry, rz]``, each >= 0 (N·s/m and N·m·s/rad at
        α = 1, N·(s/m)^α otherwise).
    exponent : float
        α, in [0.2, 2]; 1 is a linear viscous damper.
    max_damping : sequence of 6 floats, optional
        The largest tangent damping per DOF (N·s/m, N·m·s/rad) the plant that
        integrates the damper takes stably; none by default.

    Attributes
    ----------
    damper_force : ndarray, shape (6,)
        The damper's share of the last loads returned (N, N·m).
    damping : ndarray, shape (6,)
    exponent : float
    """

    def __init__(self, base: Specimen, damping, exponent: float = 1.0, max_damping=None):
        damping = _six_non_negative(damping, "damping")
        if not 0.2 <= exponent <= 2.0:
            raise ValueError(f"the damper's exponent must be in [0.2, 2], got {exponent!r}")
        self._max_secant = None
        if max_damping is not None:
            self._max_secant = _six_non_negative(max_damping, "max_damping") / max(1.0, exponent)
        self.base = base
        self.name = base.name
        self.damping = damping
        self.exponent = float(exponent)
        self.damper_force = np.zeros(6)
        self._u_last: np.ndarray | None = None

    def elastic_stiffness(self) -> np.ndarray:
        """The base specimen's: the damper adds no stiffness."""
        return self.base.elastic_stiffness()

    def force(self, velocity: np.ndarray) -> np.ndarray:
        """The damper's loads (6,) at the top's ``velocity`` (6,, m/s and rad/s)."""
        speed = np.abs(velocity)
        magnitude = self.damping * speed ** self.exponent
        if self._max_secant is not None:
            magnitude = np.minimum(magnitude, self._max_secant * speed)
        return magnitude * np.sign(velocity)

    def respond_over(self, u: np.ndarray, dt_s: float) -> np.ndarray:
        """Advance to ``u`` (6,) reached ``dt_s`` seconds after the last call; return
        the base's loads plus the damper's at v = (u − u_last)/dt_s."""
        if not dt_s > 0:
            raise ValueError(f"the time since the last call must be > 0 s, got {dt_s!r}")
        u = _as6(u)
        loads = self.base.respond(u)
        if self._u_last is not None:
            self.damper_force = self.force((u - self._u_last) / dt_s)
        self._u_last = u.copy()
        return loads + self.damper_force

    def respond(self, u: np.ndarray) -> np.ndarray:
        """Advance the base to ``u`` (6,); its loads plus the last damper force."""
        u = _as6(u)
        loads = self.base.respond(u)
        self._u_last = u.copy()
        return loads + self.damper_force

    def peek(self, u: np.ndarray) -> np.ndarray:
        """The base's loads at ``u`` (6,) plus the last damper force; state unchanged."""
        return self.base.peek(u) + self.damper_force

    def reset(self) -> None:
        """The base's virgin state, the damper at rest."""
        self.base.reset()
        self.damper_force = np.zeros(6)
        self._u_last = None


def _six_non_negative(values, what: str) -> np.ndarray:
    array = np.array(values, dtype=float)
    if array.shape != (6,) or not np.isfinite(array).all() or (array < 0).any():
        raise ValueError(f"{what} is six finite values >= 0, got {array.tolist()}")
    return array


_KINDS = {c.name: c for c in (NullSpecimen, LinearBeamColumn, RCPier, BoltedAngleColumn)}


def make_specimen(kind: str, **params) -> Specimen:
    """Build a specimen by kind.

    Parameters
    ----------
    kind : {"linear-beam-column", "rc-pier", "bolted-angle-column", "none"}
    **params : float
        Fields of the kind's parameter dataclass (SI units); omitted ones take
        their defaults.

    Raises
    ------
    ValueError
        Unknown kind or parameter, or a value not finite or outside its range.
    """
    cls = _KINDS.get(kind)
    if cls is None:
        raise ValueError(f"unknown specimen kind {kind!r}; expected one of {sorted(_KINDS)}")
    known = {f.name for f in fields(cls.params_type)}
    unknown = sorted(set(params) - known)
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown} for specimen {kind!r}; "
                         f"valid: {sorted(known)}")
    return cls(**params)
