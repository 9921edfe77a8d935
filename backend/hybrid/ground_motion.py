"""Ground-motion records: PEER AT2 and two-column text/CSV, scaling, baseline
correction (report §7.4.3) and the model's effective force.

Accelerations are m/s² from reading on (an AT2 record is in g: converted once,
here). Each component has an influence vector ι over the global DOFs (its
direction) and a scale; the effective earthquake force of Eq. 2.1 is
f(t) = −M·Σ_c ι_c·s_c·a_c(t). Records are resampled to the integration step by
linear interpolation and taken as zero after their end.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

G_M_PER_S2 = 9.80665
_NPTS_DT = re.compile(r"NPTS\s*=\s*(\d+)\s*,\s*DT\s*=\s*([0-9.eE+-]+)", re.IGNORECASE)
_SEPARATOR = re.compile(r"[,;\s]+")


class GroundMotionError(ValueError):
    """A record that cannot be read or used; the message names the file."""


@dataclass(frozen=True)
class Record:
    """One acceleration history: samples at t = i·dt_s.

    Attributes
    ----------
    dt_s : float
        Sampling interval (s).
    acceleration_m_s2 : numpy.ndarray
        Ground acceleration (m/s²), first sample at t = 0.
    """

    dt_s: float
    acceleration_m_s2: np.ndarray

    @property
    def duration_s(self) -> float:
        """Time of the last sample (s)."""
        return (len(self.acceleration_m_s2) - 1) * self.dt_s

    def at(self, times_s: np.ndarray) -> np.ndarray:
        """The acceleration (m/s²) at ``times_s`` by linear interpolation, 0 after the end."""
        t = np.arange(len(self.acceleration_m_s2)) * self.dt_s
        return np.interp(times_s, t, self.acceleration_m_s2, left=0.0, right=0.0)


def read_at2(path: Path) -> Record:
    """A PEER AT2 record: 4 header lines (line 4 ``NPTS= n, DT= dt SEC``), values in g."""
    lines = _read_lines(path)
    if len(lines) < 5:
        raise GroundMotionError(f"{path}: an AT2 file has 4 header lines, then the values")
    match = _NPTS_DT.search(lines[3])
    if match is None:
        raise GroundMotionError(f"{path}: line 4 must give 'NPTS= n, DT= dt SEC'")
    npts, dt = int(match.group(1)), float(match.group(2))
    values = []
    for number, line in enumerate(lines[4:], start=5):
        try:
            values.extend(float(v) for v in line.split())
        except ValueError:
            # The line number, not its text: an error may reach a client that cannot read the file.
            raise GroundMotionError(f"{path}: line {number} has a value that is not a number") from None
    if len(values) != npts:
        raise GroundMotionError(f"{path}: header says NPTS={npts}, the file has {len(values)} values")
    return _record(path, dt, np.array(values) * G_M_PER_S2)


def read_two_column(path: Path, units: str = "m/s2") -> Record:
    """Time (s) and acceleration per line, separated by spaces, commas or semicolons.

    Lines starting with ``#`` and a first line that is not numbers (a CSV
    header) are skipped. The times must be evenly spaced from 0. ``units``:
    ``"m/s2"`` or ``"g"``.
    """
    rows = []
    for number, line in enumerate(_read_lines(path), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f for f in _SEPARATOR.split(text) if f]
        try:
            row = [float(f) for f in fields]
        except ValueError:
            if not rows and number == 1:
                continue
            raise GroundMotionError(f"{path}: line {number} is not two numbers") from None
        if len(row) != 2:
            raise GroundMotionError(f"{path}: line {number} must have two columns (time, acceleration)")
        rows.append(row)
    if len(rows) < 2:
        raise GroundMotionError(f"{path}: needs at least two samples")
    data = np.array(rows)
    t, acc = data[:, 0], data[:, 1]
    dt = (t[-1] - t[0]) / (len(t) - 1)
    if not dt > 0 or abs(t[0]) > 1e-6 * dt or np.max(np.abs(np.diff(t) - dt)) > 1e-6 * dt:
        raise GroundMotionError(f"{path}: times must start at 0 and be evenly spaced")
    return _record(path, dt, acc * _unit_factor(path, units))


def read_record(path: Path, file_format: str, units: str | None = None) -> Record:
    """Read ``path`` as ``"at2"`` (always g) or ``"two-column"`` (``units``, default m/s²)."""
    if file_format == "at2":
        if units not in (None, "g"):
            raise GroundMotionError(f"{path}: AT2 records are in g")
        return read_at2(path)
    if file_format == "two-column":
        return read_two_column(path, units or "m/s2")
    raise GroundMotionError(f"{path}: unknown format {file_format!r} (at2 or two-column)")


def baseline_correct(record: Record) -> Record:
    """Linear baseline correction (report §7.4.3): no residual ground displacement.

    The report integrates twice by the trapezoid rule and removes the residual
    displacement linearly in time; differentiated twice, a correction linear
    in displacement vanishes from the acceleration. So the correction is taken
    linear in the acceleration, a − (c₀ + c₁·t), with c₀, c₁ chosen so that the
    same trapezoid integrals end with zero velocity and zero displacement.
    """
    acc = record.acceleration_m_s2
    dt = record.dt_s
    t = np.arange(len(acc)) * dt
    ends = [_ends(*integrate_trapezoid(y, dt)) for y in (acc, np.ones_like(t), t)]
    (v_end, d_end), (v0, d0), (v1, d1) = ends
    c0, c1 = np.linalg.solve([[v0, v1], [d0, d1]], [v_end, d_end])
    return Record(dt, acc - c0 - c1 * t)


def integrate_trapezoid(acceleration_m_s2: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Velocity (m/s) and displacement (m) at each sample, from rest, by the trapezoid rule."""
    a = np.asarray(acceleration_m_s2, dtype=float)
    v = np.concatenate(([0.0], np.cumsum(0.5 * dt_s * (a[1:] + a[:-1]))))
    d = np.concatenate(([0.0], np.cumsum(0.5 * dt_s * (v[1:] + v[:-1]))))
    return v, d


def _ends(v, d) -> tuple[float, float]:
    return float(v[-1]), float(d[-1])


class GroundMotion:
    """The components of one earthquake over the model's global DOFs.

    Parameters
    ----------
    records : list of Record
        One per component, already scaled and corrected.
    directions : array_like, (components, n)
        ι_c, the influence vector of each component over the global DOFs.
    mass : array_like, (n, n)
        M (kg).
    dt_s : float
        The integration step (s).
    steps : int
        Steps to prepare (samples at t = 0 … steps·dt_s).
    """

    def __init__(self, records, directions, mass, dt_s, steps):
        influence = np.array(directions, dtype=float)
        times = np.arange(steps + 1) * dt_s
        #: (steps + 1, components): each component's acceleration at t = i·dt (m/s²).
        self.accelerations = np.column_stack([r.at(times) for r in records])
        #: (steps + 1, n): f_i = −M·Σ_c ι_c·a_c(t_i) (N).
        self.forces = -(self.accelerations @ influence) @ np.asarray(mass, dtype=float).T

    def force(self, step: int) -> np.ndarray:
        """f at t = step·dt (N)."""
        return self.forces[step]


def record_steps(record: Record, dt_s: float) -> int:
    """Integration steps of ``dt_s`` that the record covers."""
    return int(math.floor(record.duration_s / dt_s + 1e-9))


def _record(path, dt, acc) -> Record:
    if not (math.isfinite(dt) and dt > 0):
        raise GroundMotionError(f"{path}: DT must be a time step > 0 s, got {dt}")
    if not np.all(np.isfinite(acc)):
        raise GroundMotionError(f"{path}: values must be finite")
    return Record(float(dt), acc)


def _unit_factor(path, units) -> float:
    factors = {"m/s2": 1.0, "g": G_M_PER_S2}
    if units not in factors:
        raise GroundMotionError(f"{path}: units must be 'm/s2' or 'g', got {units!r}")
    return factors[units]


def _read_lines(path: Path) -> list[str]:
    try:
        return Path(path).read_text().splitlines()
    except OSError as error:
        raise GroundMotionError(f"{path}: cannot read: {error.strerror}") from error
    except UnicodeDecodeError:
        raise GroundMotionError(f"{path}: not a text file") from None
