"""Verification by single-axis moves in Cartesian space (report §4.3.4 step 8, §4.4.3).

For each axis i the platform is commanded to +a_i and −a_i (every other axis
held at zero) and back to zero, and the external system measures the pose at
every stop. Displacements are taken from the mean of the zero readings just
before and after that axis' moves. From them:

- crosstalk (Table 4.7): the response of axis j to a move in axis i,
  (d_j(+a_i) − d_j(−a_i)) / (2 a_i), in the report's units mm/mm, °/mm, mm/°
  or °/°; the diagonal is the axis itself (≈ 1);
- accuracy (Table 4.8): the largest |d_i − target_i| in the loading direction,
  also in % of the full stroke, taken as the whole range 2·capacity of
  Table 3.1. That is the definition Table 4.8's x and y rows follow
  (0.378 mm ≈ 0.37 % of 101.6 mm, 0.195 mm ≈ 0.39 % of 50.8 mm); its z and
  rotation rows imply divisors of ~45 mm and ~13.5°, which match no capacity.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from control_worker.calibration.procedure import move, read_point
from control_worker.calibration.sensitivity import CalibrationError
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import DOF_NAMES, Geometry

#: ``on_progress(done, total, what)``: ``done`` of ``total`` stops measured, ``what`` the stop next.
ProgressCallback = Callable[[int, int, str], None]

_DEG = math.radians(1.0)
# Report Table 3.1: single-axis capacities (half ranges), m and rad.
CARTESIAN_CAPACITY = {
    "fifth-scale": (0.0508, 0.0254, 0.0254, 16.0 * _DEG, 12.0 * _DEG, 16.0 * _DEG),
    "full-scale": (0.254, 0.127, 0.127, 16.0 * _DEG, 11.8 * _DEG, 16.0 * _DEG),
}
# Amplitudes for the 1/5th-scale box, m and rad; translations scale with the strokes.
FIFTH_SCALE_AMPLITUDES = (0.020, 0.010, 0.010, 3.0 * _DEG, 3.0 * _DEG, 3.0 * _DEG)
_FIFTH_SCALE_X_STROKE_M = 0.0508
VERIFICATION_STOPS = 19          # zero, then +a_i, −a_i and zero for each of the six axes
DISPLAY_UNITS = np.array([1e3, 1e3, 1e3, 180.0 / math.pi, 180.0 / math.pi, 180.0 / math.pi])  # mm, deg


def cartesian_capacity(geometry: Geometry) -> np.ndarray:
    """Table 3.1 capacity per axis for a preset box, shape (6,), m and rad."""
    for family, capacity in CARTESIAN_CAPACITY.items():
        if geometry.name.startswith(family):
            return np.array(capacity)
    raise CalibrationError(f"no Table 3.1 capacity for geometry {geometry.name!r}; give capacity_m")


def default_amplitudes(geometry: Geometry) -> np.ndarray:
    """20, 10, 10 mm and 3°, 3°, 3° on the 1/5th-scale box; translations scaled by the X stroke."""
    scale = geometry.stroke_limit_m[0] / _FIFTH_SCALE_X_STROKE_M
    return np.array(FIFTH_SCALE_AMPLITUDES) * np.array([scale] * 3 + [1.0] * 3)


def _six_positive(value, name: str) -> np.ndarray:
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise CalibrationError(f"{name} must be six numbers") from None
    if out.shape != (6,) or not np.all(np.isfinite(out)) or not np.all(out > 0):
        raise CalibrationError(f"{name} must be six positive finite numbers, got {value!r}")
    return out


@dataclass(frozen=True)
class VerificationResult:
    """Single-axis moves and their measured displacements (SI: m and rad).

    Attributes
    ----------
    amplitudes : ndarray, shape (6,)
        a_i.
    capacity : ndarray, shape (6,)
        Table 3.1 half ranges.
    displacements : ndarray, shape (6, 2, 6)
        [axis moved, (+a, −a), measured axis].
    """

    amplitudes: np.ndarray
    capacity: np.ndarray
    displacements: np.ndarray

    @property
    def targets(self) -> np.ndarray:
        """Commanded displacements, shape (6, 2, 6)."""
        return np.stack((np.diag(self.amplitudes), -np.diag(self.amplitudes)), axis=1)

    @property
    def crosstalk(self) -> np.ndarray:
        """Table 4.7: response of axis j (column) per unit move of axis i (row), mm and deg."""
        slope = (self.displacements[:, 0, :] - self.displacements[:, 1, :]) / (2.0 * self.amplitudes[:, None])
        return slope * DISPLAY_UNITS[None, :] / DISPLAY_UNITS[:, None]

    @property
    def mean_crosstalk(self) -> float:
        """Mean |off-diagonal| of :attr:`crosstalk`."""
        return float(np.mean(np.abs(self.crosstalk[~np.eye(6, dtype=bool)])))

    @property
    def max_error(self) -> np.ndarray:
        """Table 4.8: largest |error| in the loading direction per axis, shape (6,), m and rad."""
        errors = self.displacements - self.targets
        return np.array([np.max(np.abs(errors[i, :, i])) for i in range(6)])

    @property
    def max_error_percent_full_stroke(self) -> np.ndarray:
        """:attr:`max_error` in % of the full stroke 2·capacity (Table 4.8)."""
        return 100.0 * self.max_error / (2.0 * self.capacity)

    def to_dict(self) -> dict:
        return {"axes": list(DOF_NAMES), "amplitudes": self.amplitudes.tolist(),
                "capacity": self.capacity.tolist(), "displacements": self.displacements.tolist(),
                "crosstalk": self.crosstalk.tolist(), "mean_crosstalk": self.mean_crosstalk,
                "max_error": self.max_error.tolist(),
                "max_error_percent_full_stroke": self.max_error_percent_full_stroke.tolist()}


def verify(runner: StepRunner, measure: Callable[[], np.ndarray], settings: RampHoldSettings,
           amplitudes=None, capacity_m=None, samples: int = 1000,
           on_progress: ProgressCallback | None = None) -> VerificationResult:
    """Move one axis at a time to ±a_i and measure externally (report §4.4.3).

    ``amplitudes`` default to :func:`default_amplitudes`, ``capacity_m`` to
    :func:`cartesian_capacity`. Raises :class:`CalibrationError` before any
    motion when a move would need strokes beyond the runner's stroke limits.
    The box ends at the zero pose. ``on_progress`` is told before the first
    stop and after every one of the 19 (zero, then ±a_i and zero per axis).
    """
    geometry = runner.kinematics.geometry
    amps = _six_positive(default_amplitudes(geometry) if amplitudes is None else amplitudes, "amplitudes")
    capacity = cartesian_capacity(geometry) if capacity_m is None else _six_positive(capacity_m, "capacity_m")
    if samples < 2:
        raise CalibrationError("verification needs at least 2 samples per stop")
    for i in range(6):
        for sign in (1.0, -1.0):
            target = np.zeros(6)
            target[i] = sign * amps[i]
            beyond = runner.limits.stroke.violations(runner.kinematics.inverse(target))
            if beyond:
                raise CalibrationError(
                    f"verification move {sign * amps[i] * DISPLAY_UNITS[i]:+g} "
                    f"{'mm' if i < 3 else 'deg'} in {DOF_NAMES[i]} needs a stroke beyond the limits "
                    f"(actuator {beyond[0][0] + 1}: {beyond[0][1] * 1e3:.2f} mm); use a smaller amplitude")
    tell = _counter(on_progress, VERIFICATION_STOPS)
    zero = np.zeros(6)
    tell("zero")
    move(runner, zero, settings, cartesian=True)
    before = read_point(runner, measure, samples)
    displacements = np.empty((6, 2, 6))
    for i in range(6):
        stops = []
        for sign in (1.0, -1.0):
            target = np.zeros(6)
            target[i] = sign * amps[i]
            tell(f"{'+' if sign > 0 else '−'}{DOF_NAMES[i]}")
            move(runner, target, settings, cartesian=True)
            stops.append(read_point(runner, measure, samples).pose)
        tell("zero")
        move(runner, zero, settings, cartesian=True)
        after = read_point(runner, measure, samples)
        displacements[i] = np.array(stops) - (before.pose + after.pose) / 2.0
        before = after
    tell(None)
    return VerificationResult(amps, capacity, displacements)


@dataclass(frozen=True)
class HeldOutResult:
    """Combined moves to poses not used for the identification (SI: m and rad).

    Attributes
    ----------
    poses : ndarray, shape (n, 6)
        Commanded poses (displacements from the zero pose).
    displacements : ndarray, shape (n, 6)
        Measured displacements from the zero pose.
    capacity : ndarray, shape (6,)
        Table 3.1 half ranges.
    """

    poses: np.ndarray
    displacements: np.ndarray
    capacity: np.ndarray

    @property
    def max_error(self) -> np.ndarray:
        """Largest |measured − commanded| per axis over the poses, shape (6,)."""
        return np.max(np.abs(self.displacements - self.poses), axis=0)

    @property
    def max_error_percent_full_stroke(self) -> np.ndarray:
        """:attr:`max_error` in % of the full stroke 2·capacity (as Table 4.8)."""
        return 100.0 * self.max_error / (2.0 * self.capacity)

    def to_dict(self) -> dict:
        return {"poses": self.poses.tolist(), "displacements": self.displacements.tolist(),
                "max_error": self.max_error.tolist(),
                "max_error_percent_full_stroke": self.max_error_percent_full_stroke.tolist()}


def verify_poses(runner: StepRunner, measure: Callable[[], np.ndarray], poses, settings: RampHoldSettings,
                 capacity_m=None, samples: int = 200, on_progress: ProgressCallback | None = None) -> HeldOutResult:
    """Move to each pose of ``poses`` (n, 6) and back to zero, measuring every stop.

    Displacements are from the mean of the zero readings before and after each
    pose. Raises :class:`CalibrationError` before any motion when a pose needs
    strokes beyond the runner's limits. The box ends at the zero pose.
    ``on_progress`` is told before the first stop and after every one of the
    2n + 1.
    """
    geometry = runner.kinematics.geometry
    targets = np.array(poses, dtype=float)
    if targets.ndim != 2 or targets.shape[1] != 6 or not np.all(np.isfinite(targets)) or len(targets) == 0:
        raise CalibrationError("verification poses must be finite, shape (n, 6)")
    capacity = cartesian_capacity(geometry) if capacity_m is None else _six_positive(capacity_m, "capacity_m")
    for k, target in enumerate(targets, start=1):
        beyond = runner.limits.stroke.violations(runner.kinematics.inverse(target))
        if beyond:
            raise CalibrationError(f"verification pose {k} needs a stroke beyond the limits "
                                   f"(actuator {beyond[0][0] + 1}: {beyond[0][1] * 1e3:.2f} mm)")
    tell = _counter(on_progress, 2 * len(targets) + 1)
    zero = np.zeros(6)
    tell("zero")
    move(runner, zero, settings, cartesian=True)
    before = read_point(runner, measure, samples).pose
    displacements = np.empty_like(targets)
    for k, target in enumerate(targets):
        tell(f"pose {k + 1} of {len(targets)}")
        move(runner, target, settings, cartesian=True)
        stop = read_point(runner, measure, samples).pose
        tell("zero")
        move(runner, zero, settings, cartesian=True)
        after = read_point(runner, measure, samples).pose
        displacements[k] = stop - (before + after) / 2.0
        before = after
    tell(None)
    return HeldOutResult(targets, displacements, capacity)


def _counter(on_progress: ProgressCallback | None, total: int) -> Callable[[str | None], None]:
    """``tell(next stop)`` before each stop and ``tell(None)`` after the last: ``on_progress``
    with the stops measured so far."""
    done = -1

    def tell(next_stop: str | None) -> None:
        nonlocal done
        done += 1
        if on_progress is not None:
            on_progress(done, total, "done" if next_stop is None else f"stop {done + 1} of {total}: {next_stop}")

    return tell
