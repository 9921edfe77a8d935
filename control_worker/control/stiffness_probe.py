"""The initial stiffness Jacobian as a lab measures it: small probes around the pose.

Mixed mode (§5.3) starts its Broyden iteration (Eqs. 5.9-5.12) from a 6×6
stiffness K at the control point. A real box has no model of its specimen to
read K from, so it measures it: from the pose ``u0`` it ramps each DOF i in
turn to ``u0 + a_i·e_i`` and ``u0 − a_i·e_i`` (ramp-hold steps, §5.2), back to
``u0`` after each DOF, and fits K to the measured increments by least squares,

    Δf_k ≈ K·Δu_k   for every probe k (Δ from the hold-averaged pose and loads,
                    Eq. 5.6, measured at ``u0`` just before the DOF's probes),

so the cross terms come from the loads the other DOFs see. The probes cover
all six DOFs, the load-controlled ones included.

A force bound keeps the probes small: each DOF is first probed at a fraction
of its amplitude; when the load change extrapolated to the full amplitude
(by the motion the first probe measured) would exceed the bound on any load,
the + probe is scaled down to meet it, and the − probe again by what the +
probe measured (a servo that lags a tiny first probe extrapolates too low a
load). Every probe at its full amplitude is checked against the limits (targets,
strokes, increments) and the start loads ± the bound against the load band
before anything moves; one beyond them refuses the whole measurement.

What is reported: the symmetric part of the fit (the K kept), the fit itself,
the condition number of the diagonally scaled K (unit-free), per DOF the load
change of its probes against the load noise and its displacement against the
displacement noise (both propagated from the sensors' noise through the
kinematics at ``u0``), and a warning for each DOF too soft (load change within
``min_signal_to_noise`` of the load noise) or too stiff (the force bound left
a displacement within it of the displacement noise) to measure with the box's
resolution.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult
from control_worker.geometry import DOF_NAMES
from control_worker.kinematics import Kinematics, as_pose
from control_worker.limits import LimitKind, Limits, LimitViolation

Six = tuple[float, float, float, float, float, float]

#: The + probe aims at this fraction of the force bound: its load is extrapolated
#: from a first probe of a few µm, good to ~25 % (the − probe's, from the + one, is exact).
FIRST_ESTIMATE_MARGIN = 0.8
#: The record kind a measurement is journaled as (stored with the run, DESIGN §6).
RECORD_KIND = "stiffness-probe"


class StiffnessProbeSettings(BaseModel):
    """Probe amplitudes, the force bound, the sensors' noise (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    amplitude: Six = Field((1e-4, 1e-4, 1e-4, 0.01, 0.01, 0.01),
                           description="largest probe per DOF, m and rad")
    first_fraction: float = Field(0.05, gt=0, le=1,
                                  description="the first probe of each DOF, as a fraction of its amplitude")
    max_load_change: Six = Field((1000.0, 1000.0, 1000.0, 50.0, 50.0, 50.0),
                                 description="largest load change a probe may cause, N and N·m")
    load_cell_noise_n: float = Field(2.0, gt=0, description="σ of one load-cell reading, N")
    lvdt_noise_m: float = Field(1.5e-6, gt=0, description="σ of one LVDT reading, m")
    min_signal_to_noise: float = Field(
        5.0, gt=0, description="a probe's load change and displacement must be this many σ of one reading")
    # Stroke tolerance 3 µm, not §5.2.3's 10-20 µm: a probe of a few µm on a stiff
    # specimen must go where it is sent (the mean of 20 LVDT readings has σ ≈ 0.3 µm).
    ramp: RampHoldSettings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.5, tolerance_m=(3e-6,) * 6)

    @field_validator("amplitude", "max_load_change")
    @classmethod
    def _positive(cls, value: Six) -> Six:
        if any(v <= 0 for v in value):
            raise ValueError("probe amplitudes and load bounds must be positive")
        return value


@dataclass
class StiffnessMeasurement:
    """What a probe measured (SI units; DOF order x, y, z, rx, ry, rz)."""

    stiffness: np.ndarray         # (6, 6) symmetric part of the fit: the K kept
    fitted: np.ndarray            # (6, 6) least-squares fit of Δf = K·Δu
    condition_number: float       # of D^-½·K·D^-½, D = diag(K); inf without a positive diagonal
    amplitudes: np.ndarray        # probe amplitude used per DOF, m or rad
    load_change: np.ndarray       # mean |Δf_i| of DOF i's ± probes, N or N·m
    load_noise: np.ndarray        # σ of one reading of load i
    displacement: np.ndarray      # mean |Δu_i| of DOF i's ± probes, m or rad
    displacement_noise: np.ndarray
    residual: np.ndarray          # rms of Δf − K·Δu per load, N or N·m
    start_pose: np.ndarray
    start_loads: np.ndarray
    measured: np.ndarray          # pose after the return to the start
    loads: np.ndarray
    step: int                     # the last probe's step number
    increments: list[dict] = field(default_factory=list)     # {"dof", "du", "df"} per probe
    warnings: list[str] = field(default_factory=list)

    @property
    def load_resolution(self) -> np.ndarray:
        """Per DOF: its probes' load change in σ of one load reading."""
        return self.load_change / self.load_noise

    @property
    def displacement_resolution(self) -> np.ndarray:
        """Per DOF: its probes' displacement in σ of one pose reading."""
        return self.displacement / self.displacement_noise

    @property
    def usable(self) -> bool:
        """Finite with a positive diagonal: a K mixed mode can start from."""
        return bool(np.all(np.isfinite(self.stiffness)) and np.all(np.diag(self.stiffness) > 0))

    def to_dict(self) -> dict:
        """The journal record (its ``target`` and ``command`` are the start pose)."""
        return {
            "kind": RECORD_KIND, "step": self.step, "iterations": len(self.increments),
            "converged": self.usable, "target": self.start_pose.tolist(),
            "command": self.start_pose.tolist(), "measured": self.measured.tolist(),
            "loads": self.loads.tolist(), "stiffness": self.stiffness.tolist(),
            "fitted_stiffness": self.fitted.tolist(), "condition_number": self.condition_number,
            "amplitudes": self.amplitudes.tolist(), "load_change": self.load_change.tolist(),
            "load_noise": self.load_noise.tolist(), "load_resolution": self.load_resolution.tolist(),
            "displacement": self.displacement.tolist(),
            "displacement_noise": self.displacement_noise.tolist(),
            "displacement_resolution": self.displacement_resolution.tolist(),
            "residual": self.residual.tolist(), "start_pose": self.start_pose.tolist(),
            "start_loads": self.start_loads.tolist(), "increments": self.increments,
            "warnings": list(self.warnings), "usable": self.usable,
        }


class StiffnessProbe:
    """Measures the 6×6 stiffness at the control point around a pose.

    Parameters
    ----------
    kinematics : Kinematics
        The controller's (the noise propagation and the stroke checks).
    limits : Limits
        The limits in force: probes beyond them are refused before any motion.
    settings : StiffnessProbeSettings, optional
    """

    def __init__(self, kinematics: Kinematics, limits: Limits, settings: StiffnessProbeSettings | None = None):
        self.kinematics = kinematics
        self.limits = limits
        self.settings = settings or StiffnessProbeSettings()

    def check(self, start_pose, start_loads) -> None:
        """Raise :class:`LimitViolation` (nothing moves) when a probe at full
        amplitude, or a load change up to the bound, would be beyond the limits."""
        start = as_pose(start_pose, "start pose")
        amplitude = np.array(self.settings.amplitude)
        path = [start]
        for i in range(6):
            for sign in (1.0, -1.0):
                probe = start.copy()
                probe[i] += sign * amplitude[i]
                path += [probe, start]
        strokes = [self.kinematics.inverse(pose) for pose in path]
        for k in range(1, len(path)):
            self.limits.check_target(path[k], strokes[k], path[k - 1], strokes[k - 1])
        bound = np.array(self.settings.max_load_change)
        loads = np.asarray(start_loads, dtype=float)
        beyond = [event for sign in (1.0, -1.0)
                  for event in self.limits.violations(strokes[0], np.zeros(6), start, loads + sign * bound)
                  if event.kind is LimitKind.LOAD]
        if beyond:
            raise LimitViolation(beyond)

    def procedure(self, start_pose, start_loads) -> Generator[tuple[np.ndarray, RampHoldSettings],
                                                                StepResult, StiffnessMeasurement]:
        """The measurement as a plan: yields (Cartesian target, ramp settings) for
        each probe, receives its :class:`StepResult`, returns the
        :class:`StiffnessMeasurement`. Checked (:meth:`check`) before the first ramp."""
        start = as_pose(start_pose, "start pose")
        self.check(start, start_loads)
        s = self.settings
        amplitude, bound = np.array(s.amplitude), np.array(s.max_load_change)
        reference = yield start.copy(), s.ramp             # the baseline, where the box is
        baseline_loads = reference.loads
        rows_du, rows_df, increments = [], [], []
        used, load_change, displacement = np.zeros(6), np.zeros(6), np.zeros(6)

        def target(i: int, offset: float) -> np.ndarray:
            pose = start.copy()
            pose[i] += offset
            return pose

        load_noise, displacement_noise = self._noise(start)
        for i in range(6):
            probes = [(yield target(i, s.first_fraction * amplitude[i]), s.ramp)]
            # The load at the full amplitude, extrapolated from the motion measured, taken as
            # at least one reading's noise (a motion below it would extrapolate noise); the −
            # probe is scaled by what the + one measured, and the limits still trip on a load.
            moved = max(abs(probes[0].measured[i] - reference.measured[i]), displacement_noise[i])
            extrapolated = (probes[0].loads - reference.loads) * (amplitude[i] / moved)
            positive = amplitude[i] * _within(FIRST_ESTIMATE_MARGIN * bound, extrapolated)
            probes.append((yield target(i, positive), s.ramp))
            # The − probe scaled by what the + one measured.
            negative = positive * _within(bound, probes[1].loads - reference.loads)
            probes.append((yield target(i, -negative), s.ramp))
            used[i] = min(positive, negative)
            for probe in probes:
                du, df = probe.measured - reference.measured, probe.loads - reference.loads
                rows_du.append(du)
                rows_df.append(df)
                increments.append({"dof": DOF_NAMES[i], "du": du.tolist(), "df": df.tolist()})
            load_change[i] = np.mean([abs(p.loads[i] - reference.loads[i]) for p in probes[1:]])
            displacement[i] = np.mean([abs(p.measured[i] - reference.measured[i]) for p in probes[1:]])
            reference = yield start.copy(), s.ramp          # back to the start: the next DOF's reference
        du, df = np.array(rows_du), np.array(rows_df)
        fitted = _least_squares(du, df, amplitude)
        symmetric = 0.5 * (fitted + fitted.T)
        measurement = StiffnessMeasurement(
            stiffness=symmetric, fitted=fitted, condition_number=_scaled_condition(symmetric),
            amplitudes=used, load_change=load_change, load_noise=load_noise, displacement=displacement,
            displacement_noise=displacement_noise,
            residual=np.sqrt(np.mean((df - du @ fitted.T) ** 2, axis=0)),
            start_pose=start, start_loads=np.array(baseline_loads), measured=reference.measured,
            loads=reference.loads, step=reference.step, increments=increments)
        measurement.warnings = _warnings(measurement, s.min_signal_to_noise)
        return measurement

    def _noise(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """σ of one reading of each load and each pose DOF at ``pose``, from the
        load cells' and LVDTs' σ (loads through J_kᵀ, the pose through J_k⁻¹)."""
        to_loads = np.column_stack([self.kinematics.loads_to_cartesian(e, pose) for e in np.eye(6)])
        to_pose = np.linalg.inv(self.kinematics.jacobian(pose))
        return (self.settings.load_cell_noise_n * np.sqrt(np.sum(to_loads ** 2, axis=1)),
                self.settings.lvdt_noise_m * np.sqrt(np.sum(to_pose ** 2, axis=1)))


def _within(bound: np.ndarray, load_change: np.ndarray) -> float:
    """The factor (≤ 1) that brings every |load change| within its bound."""
    return min(1.0, float(np.min(bound / np.maximum(np.abs(load_change), 1e-300))))


def _least_squares(du: np.ndarray, df: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """K minimising Σ_k |Δf_k − K·Δu_k|², with Δu's columns scaled to the
    amplitudes first (metres and radians differ by orders of magnitude)."""
    solution, *_ = np.linalg.lstsq(du / scale, df, rcond=None)
    return (solution / scale[:, None]).T


def _scaled_condition(k: np.ndarray) -> float:
    """cond(D^-½·K·D^-½), D = diag(K): the unit-free conditioning of K."""
    diagonal = np.diag(k)
    if not np.all(np.isfinite(k)) or np.any(diagonal <= 0):
        return float("inf")
    d = 1.0 / np.sqrt(diagonal)
    return float(np.linalg.cond(k * np.outer(d, d)))


def _warnings(m: StiffnessMeasurement, threshold: float) -> list[str]:
    out = []
    for i, name in enumerate(DOF_NAMES):
        load_unit, motion_unit, motion_scale = ("N", "µm", 1e6) if i < 3 else ("N·m", "mrad", 1e3)
        if m.load_resolution[i] < threshold:
            out.append(f"{name}: too soft to measure with this box's load cells: its probes changed the "
                       f"load by {m.load_change[i]:.3g} {load_unit}, {m.load_resolution[i]:.1f}× the noise "
                       f"of one reading ({m.load_noise[i]:.2g} {load_unit}); K[{name},{name}] is uncertain")
        if m.displacement_resolution[i] < threshold:
            out.append(f"{name}: too stiff to measure with this box's displacement resolution: the force "
                       f"bound left probes of {m.displacement[i] * motion_scale:.3g} {motion_unit}, "
                       f"{m.displacement_resolution[i]:.1f}× the noise of one reading "
                       f"({m.displacement_noise[i] * motion_scale:.2g} {motion_unit}); "
                       f"K[{name},{name}] is uncertain")
    if not m.usable:
        out.append("the measured stiffness has a diagonal term that is not positive: mixed mode cannot "
                   "start from it; probe again with larger amplitudes or enter a stiffness")
    return out
