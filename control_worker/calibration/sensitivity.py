"""Sensitivity of the Cartesian displacement to the initial actuator lengths (report §4.3).

The calculated displacement for a stroke path δl with initial lengths l̄ is

    u^c|δl = Ω(l̄ + δl; l̄) − Ω(l̄; l̄)                                  (Eq. 4.16)

measured from the zero-stroke position, the report's zero (§3.3.4) and the
origin an external system measures from. The pins are fixed, so Ω(l̄; l̄) is
not zero once l̄ ≠ |p0 − q0|; subtracting it is what makes Su vanish at zero
stroke and reproduces the report's Tables 4.2 and 4.3 (the dominant elements
within a few %).

Su|δl = ∂u^c/∂l0 (Eq. 4.18) is evaluated by central differences, the
second-order form of Eq. (4.23); the paths are stacked into SU (Eq. 4.26),
which must have rank 6 (Eq. 4.27), and εl = SU⁺·εU (Eqs. 4.28-4.29).
SI units throughout: Su rows x, y, z in m/m, rx, ry, rz in rad/m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control_worker.geometry import Geometry, preset
from control_worker.kinematics import Kinematics

# Report Table 4.1, m, for the 1/5th-scale box: X1+X2, Y1, Z1, Z2 against Z3.
TABLE_4_1_PATHS_M = (
    (0.04572, 0.04572, 0.0, 0.0, 0.0, 0.0),
    (0.0, 0.0, 0.02286, 0.0, 0.0, 0.0),
    (0.0, 0.0, 0.0, 0.02032, 0.0, 0.0),
    (0.0, 0.0, 0.0, 0.0, 0.0127, -0.0127),
)
DIFFERENCE_STEP_M = 1e-5   # Δl of Eq. (4.20); the solver's 1e-12 m stop gives ~1e-7 relative error
RANK_RTOL = 1e-6           # singular values below RANK_RTOL·σ_max count as zero (difference noise)
MAX_CONDITION = 100.0      # SU with a larger condition number (SI units) is refused


class CalibrationError(ValueError):
    """A calibration that cannot be carried out as asked (paths, measurements, settings)."""


def default_paths(geometry: Geometry) -> np.ndarray:
    """Table 4.1 scaled per actuator to this box's strokes, shape (4, 6), m.

    For the 1/5th-scale boxes this is Table 4.1 itself (90 % of the X and Y
    strokes, 80 % of Z1, ±50 % of Z2 and Z3).
    """
    scale = geometry.stroke_limit_m / preset("fifth-scale-left").stroke_limit_m
    return np.array(TABLE_4_1_PATHS_M) * scale


def validate_paths(paths, geometry: Geometry) -> np.ndarray:
    """Stroke paths δl^(k) as an array of shape (n, 6), m; raises :class:`CalibrationError`.

    Every path must be six finite numbers, move at least one actuator and
    stay within the actuators' stroke limits.
    """
    try:
        out = np.array(paths, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError("stroke paths must be lists of six numbers (m)") from None
    if out.ndim != 2 or out.shape[1] != 6 or len(out) == 0:
        raise CalibrationError(f"stroke paths must have shape (n, 6), got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise CalibrationError("stroke paths contain NaN or Inf")
    for k, path in enumerate(out, start=1):
        if not np.any(path):
            raise CalibrationError(f"stroke path {k} moves no actuator")
        beyond = np.abs(path) > geometry.stroke_limit_m
        if np.any(beyond):
            j = int(np.argmax(beyond))
            raise CalibrationError(
                f"stroke path {k}: {path[j] * 1e3:.3f} mm on actuator {j + 1} is beyond its "
                f"stroke limit ±{geometry.stroke_limit_m[j] * 1e3:.3f} mm")
    return out


def calculated_displacement(geometry: Geometry, strokes, control_point_m=(0.0, 0.0, 0.0),
                            zero_strokes=None) -> np.ndarray:
    """u^c of Eq. (4.16): Ω(l̄ + δl; l̄) − Ω(l̄ + δl_zero; l̄), shape (6,), m and rad.

    ``zero_strokes`` (m) are the strokes of the reference position, zero by
    default; the procedure passes the measured ones.
    """
    kin = Kinematics(geometry, control_point_m)
    zero = np.zeros(6) if zero_strokes is None else zero_strokes
    return kin.forward(strokes, guess=np.zeros(6)) - kin.forward(zero, guess=np.zeros(6))


def sensitivity_matrix(geometry: Geometry, path, control_point_m=(0.0, 0.0, 0.0),
                       step_m: float = DIFFERENCE_STEP_M) -> np.ndarray:
    """Su|δl = ∂u^c/∂l0 at one stroke path (Eqs. 4.18, 4.20-4.23), shape (6, 6).

    Column j is [u^c(l̄ + Δl^(j)) − u^c(l̄ − Δl^(j))] / (2Δl); rows x, y, z in
    m/m and rx, ry, rz in rad/m.
    """
    lengths = geometry.initial_lengths_m
    out = np.empty((6, 6))
    for j in range(6):
        delta = np.zeros(6)
        delta[j] = step_m
        up = calculated_displacement(geometry.with_initial_lengths(lengths + delta), path, control_point_m)
        down = calculated_displacement(geometry.with_initial_lengths(lengths - delta), path, control_point_m)
        out[:, j] = (up - down) / (2.0 * step_m)
    return out


def numerical_rank(matrix: np.ndarray) -> int:
    """Rank counting singular values above ``RANK_RTOL``·σ_max (finite differences leave ~1e-12)."""
    singular = np.linalg.svd(matrix, compute_uv=False)
    return int(np.sum(singular > RANK_RTOL * singular[0]))


@dataclass(frozen=True)
class Sensitivity:
    """Sensitivity matrices of n stroke paths and their extended matrix.

    Attributes
    ----------
    paths_m : ndarray, shape (n, 6)
        δl^(k), m.
    matrices : ndarray, shape (n, 6, 6)
        Su|δl^(k) (Eq. 4.23), m/m and rad/m.
    displacements : ndarray, shape (n, 6)
        u^c|δl^(k) (Eq. 4.16), m and rad.
    rank : int
        Rank of SU (Eq. 4.27 asks for 6).
    condition_number : float
        σ_max/σ_min of SU in SI units.
    """

    paths_m: np.ndarray
    matrices: np.ndarray
    displacements: np.ndarray
    rank: int
    condition_number: float

    @property
    def extended(self) -> np.ndarray:
        """SU (Eq. 4.26), shape (6n, 6)."""
        return self.matrices.reshape(-1, 6)


def compute_sensitivity(geometry: Geometry, paths=None, control_point_m=(0.0, 0.0, 0.0),
                        max_condition: float = MAX_CONDITION) -> Sensitivity:
    """Su for every path, SU, its rank and condition number (report §4.3.4 steps 1-3).

    ``paths`` default to :func:`default_paths`. Raises :class:`CalibrationError`
    when rank(SU) < 6 (the length errors are not all observable, Eq. 4.27) or
    its condition number exceeds ``max_condition``.
    """
    chosen = validate_paths(default_paths(geometry) if paths is None else paths, geometry)
    matrices = np.array([sensitivity_matrix(geometry, p, control_point_m) for p in chosen])
    displacements = np.array([calculated_displacement(geometry, p, control_point_m) for p in chosen])
    extended = matrices.reshape(-1, 6)
    rank = numerical_rank(extended)
    if rank < 6:
        raise CalibrationError(
            f"the extended sensitivity matrix SU of {len(chosen)} stroke path(s) has rank {rank} < 6: "
            "not every initial-length error is observable (Eq. 4.27); add paths that move other actuators")
    condition = float(np.linalg.cond(extended))
    if condition > max_condition:
        raise CalibrationError(
            f"the extended sensitivity matrix SU is ill-conditioned (condition number {condition:.1f} "
            f"> {max_condition:g}); choose other stroke paths")
    return Sensitivity(chosen, matrices, displacements, rank, condition)


def solve_length_errors(extended: np.ndarray, cartesian_errors, dof_sigma=None) -> np.ndarray:
    """εl = SU⁺·εU, the least-squares solution of Eq. (4.24) (Eqs. 4.28-4.29), shape (6,), m.

    Parameters
    ----------
    extended : ndarray, shape (6n, 6)
        SU.
    cartesian_errors : array_like, shape (6n,) or (n, 6)
        εU = u^m − u^c stacked path by path (Eq. 4.25), m and rad.
    dof_sigma : array_like, shape (6,), optional
        Standard deviation of one external reading per DOF (m, rad). When
        given, every row of Eq. (4.24) is divided by its σ before the
        Moore-Penrose inverse (weighted least squares), so the rotations count
        by their precision rather than by the choice of units.
    """
    errors = np.asarray(cartesian_errors, dtype=float).reshape(-1)
    if errors.shape != (extended.shape[0],) or not np.all(np.isfinite(errors)):
        raise CalibrationError(f"εU must hold {extended.shape[0]} finite values, got shape {errors.shape}")
    if dof_sigma is None:
        return np.linalg.pinv(extended) @ errors
    sigma = np.asarray(dof_sigma, dtype=float)
    if sigma.shape != (6,) or not np.all(sigma > 0) or not np.all(np.isfinite(sigma)):
        raise CalibrationError("dof_sigma must be six positive finite standard deviations")
    weights = np.tile(1.0 / sigma, extended.shape[0] // 6)
    return np.linalg.pinv(extended * weights[:, None]) @ (errors * weights)
