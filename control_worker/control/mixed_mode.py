"""Mixed load and displacement control with a Broyden-updated stiffness (report §5.3).

Every actuator stays in displacement control; loads are reached by iterating
the displacement commands of the load-controlled axes. One step N:

1. directional ramp: displacement-controlled axes to their targets (Eq. 5.7),
   load-controlled axes held at their last command (Eq. 5.8);
2. Broyden update of the 6×6 stiffness Jacobian from the measured increments
   (Eqs. 5.9-5.12), skipped when the increment is below the noise;
3. iterative ramps: ũ ← ũ + G̃·K̃⁻¹·(f̃ᵗ − f̃ᵐ) on the load-controlled axes
   (Eq. 5.14, which prints K̃ where its inverse is meant; ``jacobian_inverse=
   "diagonal"`` uses the original code's gain/K_ii per axis), each followed by
   a Broyden update (Eq. 5.15), until |f̃ᵗ − f̃ᵐ| ≤ ef̃ on every load axis
   (Eq. 5.18); then the command and load carry to the next step (Eqs. 5.19-5.20).

Each ramp is a ramp-hold step with the digital integrator (§5.2).

Beyond the report, a step whose load does not follow its displacement ends with
the command held, before the box pushes a yielding specimen across its stroke:

- the load targets are checked against the Cartesian load band before
  anything moves (:class:`~control_worker.limits.LimitViolation`);
- a displacement budget: the load axes' command may move from where the step
  started at most ``displacement_budget_factor`` times what K̃_LL⁻¹·(f̃ᵗ − f̃)
  predicts for the step's load change (Eq. 5.14 with G̃ = 1), at least
  ``BUDGET_FLOOR_INCREMENTS`` iterative increments, never more than
  ``max_step_displacement`` (:class:`SpecimenYielding`);
- a collapsed tangent stiffness: the secant Δf_i/Δu_i of an iterative ramp
  (Eqs. 5.16-5.17 along one load axis) below ``yield_stiffness_fraction`` of
  the initial K_ii for ``yield_iterations`` ramps in a row (:class:`SpecimenYielding`);
- a load that does not approach its target: the worst load error in
  tolerances (Eq. 5.18) not ``stagnation_fraction`` smaller than
  ``stagnation_iterations`` ramps before (:class:`LoadNotApproaching`).

With ``predictor`` on (the default) the load axes also move in the directional
ramp, by what K̃ and its change along the path predict, and the iterative
increments allow for the servo's lag (``load_predictor.py``): on the RC-pier
protocol of Fig. 5.13 the iterative ramps per step fall from a mean of 2.31
(max 4) to 0.76 (max 2). Off, the steps are the report's, bit for bit.
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from control_worker.control.faults import StepFault
from control_worker.control.load_predictor import LoadPredictor
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult, StepRunner
from control_worker.geometry import DOF_NAMES
from control_worker.kinematics import as_pose
from control_worker.limits import LimitEvent, LimitKind, LimitViolation

Six = tuple[float, float, float, float, float, float]


class ControlMode(str, Enum):
    DISPLACEMENT = "displacement"
    LOAD = "load"


class MixedModeSettings(BaseModel):
    """Gains, tolerances and safeguards of the load iteration (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    load_tolerance: Six = Field((50.0, 50.0, 50.0, 5.0, 5.0, 5.0),
                                description="ef̃ of Eq. 5.18, N and N·m")
    gain: Six = Field((0.85,) * 6, description="diagonal of G̃ (the original used 0.8-0.9)")
    jacobian_inverse: Literal["submatrix", "diagonal"] = "submatrix"
    max_increment: Six = Field((1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01),
                               description="cap on each iteration's Δũ, m and rad")
    max_iterations: int = Field(20, ge=1, le=200)
    predictor: bool = Field(True, description="predict the load axes' command from earlier steps "
                            "(control/load_predictor.py); off: the report's Eqs. 5.8 and 5.14")
    noise_floor: Six = Field((3e-6, 3e-6, 3e-6, 2e-5, 2e-5, 2e-5),
                             description="a measured Δu below this in every axis skips Broyden")
    stiffness_bounds: tuple[float, float] = Field(
        (0.02, 20.0), description="updated K_ii within these multiples of the initial K_ii")
    directional: RampHoldSettings = RampHoldSettings(ramp_time_s=2.0, hold_time_s=1.0)
    # The iterative ramps stop the Z pistons within 5 µm, not the 10 µm of a plain step: a
    # stiff axial load path (the RC pier, ~22.5 kN/mm) turns the 10 µm a piston may stop
    # short into up to 225 N against a 40 N load tolerance, one more iteration where the
    # stop fell badly (Fig. 5.13's protocol: at most 4 iterative ramps a step, 3 with 5 µm).
    iterative: RampHoldSettings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5,
                                                   tolerance_m=(2e-5, 2e-5, 1e-5, 5e-6, 5e-6, 5e-6))
    # Safeguards against a specimen that yields under load control. The defaults leave the
    # report's three experiments (Figs. 5.11, 5.13, 5.14; seeds 0-2, predictor on and off,
    # elastic and measured K) and the skew-bridge hybrid run untouched: there the load axis
    # (z) moves at most 0.21 mm in a step against its 2 mm budget, its iterative secants
    # stay at 93-100 % of the initial K_zz, and the worst load error shrinks by 77 % or
    # more over three iterative ramps.
    displacement_budget_factor: float = Field(
        3.0, ge=1.0, le=100.0,
        description="a step's load axes may move this many times what K̃_LL⁻¹·(f̃ᵗ − f̃) predicts "
                    "for its load change (at least 2 max_increment): 3 leaves room for a specimen "
                    "at a third of the stiffness K̃ had when the step began and stops one that "
                    "needs more")
    max_step_displacement: Six = Field(
        (5e-3, 5e-3, 5e-3, 0.05, 0.05, 0.05),
        description="the load axes never move further than this in one step, m and rad: 5 mm "
                    "is about 4 yield drifts of the RC pier and a fifth of the 1/5th-scale box's "
                    "±25.4 mm Cartesian band; 0.05 rad (2.9°) about 4 of its torsional yield "
                    "rotations")
    yield_stiffness_fraction: float = Field(
        0.1, gt=0.0, lt=1.0,
        description="an iterative ramp's measured secant Δf_i/Δu_i on a load axis (moved more "
                    "than its noise floor) below this fraction of the initial K_ii is a yielding "
                    "specimen: the RC pier's plateau is 0-3 %, its cracked branch ~30 %")
    yield_iterations: int = Field(
        2, ge=1, le=200,
        description="that many such ramps in a row hold the box: one alone may be a piston "
                    "stopped anywhere within its stroke tolerance (more than max_iterations: off)")
    stagnation_iterations: int = Field(
        3, ge=1, le=200,
        description="the worst load error, in tolerances (Eq. 5.18), is compared with the one "
                    "that many iterative ramps before (more than max_iterations: off)")
    stagnation_fraction: float = Field(
        0.2, gt=0.0, lt=1.0,
        description="... and must have shrunk by at least this fraction: a gain of 0.85 on a "
                    "servo that follows half of each command shrinks it by 81 % in three ramps")

    @field_validator("max_step_displacement")
    @classmethod
    def _plausible_cap(cls, value: Six) -> Six:
        if any(not 0 < v <= 0.25 for v in value[:3]) or any(not 0 < v <= 0.5 for v in value[3:]):
            raise ValueError("max_step_displacement must be positive, at most 0.25 m and 0.5 rad "
                             "(a larger value is a unit typed wrong)")
        return value

    @field_validator("load_tolerance", "max_increment", "noise_floor")
    @classmethod
    def _positive(cls, value: Six) -> Six:
        if any(v <= 0 for v in value):
            raise ValueError("tolerances, increment caps and noise floors must be positive")
        return value

    @field_validator("gain")
    @classmethod
    def _stable_gain(cls, value: Six) -> Six:
        if any(not 0 < v <= 1.5 for v in value):
            raise ValueError("mixed-mode gains must be in (0, 1.5]")
        return value

    @field_validator("stiffness_bounds")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0 < value[0] < 1 < value[1]:
            raise ValueError("stiffness bounds must satisfy 0 < lower < 1 < upper")
        return value


class MixedModeNotConverged(StepFault):
    """The load iteration hit its cap; the platform holds the last command."""


class LoadRunaway(StepFault):
    """A step's load axes moved without their loads following; the platform holds
    the last command (nothing further was sent)."""


class SpecimenYielding(LoadRunaway):
    """A load axis used up its displacement budget, or its tangent stiffness collapsed."""


class LoadNotApproaching(LoadRunaway):
    """The worst load error stopped shrinking over the last iterative ramps."""


#: A step's displacement budget is at least this many iterative increments
#: (``max_increment``): a small load change still gets room for the servo's lag
#: and a stroke-tolerance stop (2 mm, 0.02 rad by default).
BUDGET_FLOOR_INCREMENTS = 2.0
#: The load not approaching its target counts only while the load axes' command moves
#: more than this many noise floors over the ramps compared (30 µm, 0.2 mrad): below
#: that, where a piston stops within its stroke tolerance (10-20 µm) decides the load
#: more than the command does. The welded column's Fz (125 kN/mm) creeps to its 40 N
#: tolerance in up to 14 ramps of under 1 µm of z each, its worst error 4 % larger to
#: 35 % smaller than three ramps before, its command moving at most 1.2 noise floors
#: over them (seeds 0-4; a DAC step on a Z actuator is 0.78 µm, 30 N).
STAGNATION_MOVE = 10.0
_LOAD_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def _load_text(axis: int, value: float) -> str:
    """A load as the operator reads it: forces in kN, moments in N·m."""
    return f"{value / 1e3:.2f} kN" if axis < 3 else f"{value:.1f} N·m"


def _percent(ratio: float) -> str:
    text = f"{ratio * 100:.0f}"
    return ("0" if text == "-0" else text) + " %"


def _distance_text(axis: int, value: float) -> str:
    """A displacement: translations in mm, rotations in mrad."""
    return f"{value * 1e3:.2f} mm" if axis < 3 else f"{value * 1e3:.1f} mrad"


@dataclass
class MixedStepResult:
    """One mixed-mode step: the target, what was reached, and how (SI units)."""

    step: int
    target: np.ndarray            # displacement or load per axis, by mode
    modes: tuple[ControlMode, ...]
    command: np.ndarray           # final Cartesian displacement command
    measured: np.ndarray          # pose at the end of the step
    loads: np.ndarray
    iterations: int               # iterative ramps after the directional one
    converged: bool
    stiffness: np.ndarray         # K after the step
    broyden_updates: int
    ramps: list[StepResult] = field(default_factory=list)

    @property
    def load_axes(self) -> list[int]:
        return [i for i, m in enumerate(self.modes) if m is ControlMode.LOAD]

    @property
    def load_error(self) -> np.ndarray:
        """f̃ᵗ − f̃ᵐ on the load-controlled axes, 0 elsewhere."""
        error = np.zeros(6)
        axes = self.load_axes
        error[axes] = self.target[axes] - self.loads[axes]
        return error

    @property
    def error(self) -> np.ndarray:
        """Target − measured in each axis's own quantity (displacement or load)."""
        error = self.target - self.measured
        error[self.load_axes] = self.load_error[self.load_axes]
        return error

    def to_dict(self) -> dict:
        last = self.ramps[-1]
        return {
            "step": self.step, "target": self.target.tolist(),
            "modes": [m.value for m in self.modes], "command": self.command.tolist(),
            "measured": self.measured.tolist(), "loads": self.loads.tolist(),
            "error": self.error.tolist(), "load_error": self.load_error.tolist(),
            "iterations": self.iterations, "converged": self.converged,
            "broyden_updates": self.broyden_updates, "stiffness": self.stiffness.tolist(),
            "ramps": len(self.ramps),
            # the actuator side of the step: its last ramp
            "target_strokes": last.target_strokes.tolist(), "strokes": last.strokes.tolist(),
            "forces": last.forces.tolist(), "commands": last.commands.tolist(),
        }


def broyden_update(stiffness: np.ndarray, du: np.ndarray, df: np.ndarray, settings: MixedModeSettings,
                   initial_diagonal: np.ndarray) -> np.ndarray | None:
    """K̃ + (Δf − K̃·Δu)·Δuᵀ / (Δuᵀ·Δu), Eqs. (5.9) and (5.15), its diagonal kept within
    ``settings.stiffness_bounds`` times ``initial_diagonal``; None (no update) when every
    |Δu_i| is below ``settings.noise_floor`` or the update is not finite."""
    if np.all(np.abs(du) < np.array(settings.noise_floor)):
        return None
    updated = stiffness + np.outer(df - stiffness @ du, du) / (du @ du)
    lower, upper = settings.stiffness_bounds
    np.fill_diagonal(updated, np.clip(np.diag(updated), lower * initial_diagonal, upper * initial_diagonal))
    return updated if np.all(np.isfinite(updated)) else None


def parse_modes(modes) -> tuple[ControlMode, ...]:
    """Six modes from names (``"displacement"``/``"load"``) or a set of load-controlled DOF names."""
    if isinstance(modes, (set, frozenset)):
        unknown = set(modes) - set(DOF_NAMES)
        if unknown:
            raise ValueError(f"unknown DOF names {sorted(unknown)}; use {', '.join(DOF_NAMES)}")
        return tuple(ControlMode.LOAD if n in modes else ControlMode.DISPLACEMENT for n in DOF_NAMES)
    out = tuple(ControlMode(m) for m in modes)
    if len(out) != 6:
        raise ValueError(f"six control modes are needed, got {len(out)}")
    return out


class MixedModeController:
    """Runs mixed load/displacement steps on a :class:`StepRunner`.

    Parameters
    ----------
    runner : StepRunner
        The box, already pressurised.
    stiffness : array_like, shape (6, 6)
        Initial stiffness Jacobian K at the control point (N/m, N/rad, N·m/m,
        N·m/rad), e.g. the specimen's elastic stiffness or a user matrix.
    settings : MixedModeSettings
    """

    def __init__(self, runner: StepRunner, stiffness, settings: MixedModeSettings | None = None):
        k = np.array(stiffness, dtype=float)
        if k.shape != (6, 6) or not np.all(np.isfinite(k)):
            raise ValueError("the initial stiffness Jacobian must be a finite 6x6 matrix")
        if np.any(np.diag(k) <= 0):
            raise ValueError("the initial stiffness Jacobian needs a positive diagonal")
        self.runner = runner
        self.settings = settings or MixedModeSettings()
        self.stiffness = k
        self._initial_diagonal = np.diag(k).copy()
        self.command = np.array(runner.target_pose)
        self.step_count = 0
        self.skipped_updates = 0
        self._last_u: np.ndarray | None = None      # the last measured pose and loads
        self._last_f: np.ndarray | None = None
        self.predictor = (LoadPredictor(self.settings.max_increment, self.settings.noise_floor,
                                        self.settings.load_tolerance)
                          if self.settings.predictor else None)

    # ---- Broyden, Eqs. (5.9) and (5.15) ---------------------------------------------
    def _update_stiffness(self, result: StepResult) -> bool:
        du = result.measured - self._last_u                              # Eqs. (5.10), (5.16)
        df = result.loads - self._last_f                                 # Eqs. (5.11), (5.17)
        self._last_u, self._last_f = result.measured, result.loads
        updated = broyden_update(self.stiffness, du, df, self.settings, self._initial_diagonal)
        if updated is None:
            self.skipped_updates += 1
            return False
        self.stiffness = updated
        return True

    def _increment(self, error: np.ndarray, axes: list[int]) -> np.ndarray:
        """G̃·K̃⁻¹·(f̃ᵗ − f̃ᵐ), Eq. (5.14), as a command increment capped per axis."""
        gain = np.array(self.settings.gain)[axes]
        sub = self.stiffness[np.ix_(axes, axes)]
        if self.settings.jacobian_inverse == "diagonal":
            step = gain * error / np.diag(sub)
        else:
            try:
                step = gain * np.linalg.solve(sub, error)
            except np.linalg.LinAlgError:
                step = gain * error / np.diag(sub)
        if self.predictor is not None:
            return self.predictor.command_increment(step, axes)
        cap = np.array(self.settings.max_increment)[axes]
        return np.clip(step, -cap, cap)

    # ---- one step ----------------------------------------------------------------
    def run_step(self, target, modes) -> MixedStepResult:
        """Reach displacements on some axes and loads on the others (blocking).

        Parameters
        ----------
        target : array_like, shape (6,)
            Per axis: displacement (m, rad) or load (N, N·m) according to ``modes``.
        modes : six ControlMode (or names), or a set of load-controlled DOF names
        """
        procedure = self.procedure(target, modes)
        request = next(procedure)
        while True:
            try:
                request = procedure.send(self.runner.run_step(*request))
            except StopIteration as done:
                return done.value

    def procedure(self, target, modes) -> Generator[tuple[np.ndarray, RampHoldSettings],
                                                     StepResult, MixedStepResult]:
        """The step as a plan: yields (Cartesian command, ramp settings) for each
        ramp, receives its :class:`StepResult`, returns the :class:`MixedStepResult`.

        Whoever runs the ramps (blocking here, the worker's loop there) sends each
        result back; the algorithm itself never touches the box.

        Raises
        ------
        LimitViolation
            A load target outside ``runner.limits.load``, before the first request.
        SpecimenYielding, LoadNotApproaching, MixedModeNotConverged
            Between two ramps: the last command sent is held (:attr:`command`).
        """
        target = as_pose(target, "target")
        modes = parse_modes(modes)
        axes = [i for i, m in enumerate(modes) if m is ControlMode.LOAD]
        shown = [i for i in range(6) if i not in axes]
        s = self.settings
        self._check_load_targets(target, axes)                           # before anything moves
        if self._last_u is None:
            # Baseline for the first Broyden increment: a zero-length ramp where the box is.
            baseline = yield self.command.copy(), s.iterative
            self._last_u, self._last_f = baseline.measured, baseline.loads
        start = self.command.copy()                                      # where the step starts
        budget = self._budget(target, axes)
        command = self.command.copy()
        command[shown] = target[shown]                                   # Eqs. (5.7), (5.8)
        predictor = self.predictor if axes else None
        if predictor is not None:
            command[axes] += predictor.directional(self.stiffness, target, self._last_u,
                                                   self._last_f, axes)
            moved = command[axes] - start[axes]
            if np.any(np.abs(moved) > budget):      # only with max_step_displacement below one increment
                command[axes] = start[axes] + np.clip(moved, -budget, budget)
        ramps = [(yield command.copy(), s.directional)]
        updates = int(self._update_stiffness(ramps[-1]))                 # Eq. (5.9)
        if predictor is not None:
            predictor.directional_done(self.stiffness, ramps[-1].measured, axes)
        tolerance = np.array(s.load_tolerance)[axes]
        iterations = 0
        worst = []                                   # the worst |error| / tolerance after each ramp
        sent = [command[axes].copy()]                # the load axes' command of each ramp
        soft = np.zeros(len(axes), dtype=int)        # ramps in a row with a collapsed secant
        while True:
            error = target[axes] - ramps[-1].loads[axes]
            if np.all(np.abs(error) <= tolerance):                       # Eq. (5.18)
                break
            worst.append(float(np.max(np.abs(error) / tolerance)))
            try:
                if iterations:
                    soft = self._check_tangent(ramps, axes, soft, command - start)
                    self._check_approach(worst, sent, error, target, axes)
                if iterations == s.max_iterations:
                    worst_axis = int(np.argmax(np.abs(error) / tolerance))
                    raise MixedModeNotConverged(
                        f"load on {DOF_NAMES[axes[worst_axis]]} still {error[worst_axis]:+.1f} from "
                        f"target after {iterations} iterations (tolerance {tolerance[worst_axis]:g}); "
                        "holding")
                increment = self._within_budget(self._increment(error, axes),         # Eq. (5.14)
                                                command[axes] - start[axes], budget, axes, ramps[-1])
            except StepFault:
                self.command = command           # held: the last command sent
                raise
            command[axes] += increment
            sent.append(command[axes].copy())
            ramps.append((yield command.copy(), s.iterative))
            if predictor is not None:
                predictor.followed(increment, (ramps[-1].measured - ramps[-2].measured)[axes], axes)
            updates += self._update_stiffness(ramps[-1])                 # Eq. (5.15)
            iterations += 1
        self.command = command                                            # Eq. (5.19)
        self.step_count += 1
        last = ramps[-1]
        return MixedStepResult(step=self.step_count, target=target, modes=modes, command=command.copy(),
                               measured=last.measured, loads=last.loads, iterations=iterations,
                               converged=True, stiffness=self.stiffness.copy(),
                               broyden_updates=updates, ramps=ramps)

    # ---- safeguards against a yielding specimen ---------------------------------------
    def _check_load_targets(self, target: np.ndarray, axes: list[int]) -> None:
        """Refuse a load target outside the Cartesian load band, before any motion."""
        limits = getattr(self.runner, "limits", None)
        if limits is None or not axes:
            return
        band = limits.load
        events = [LimitEvent(LimitKind.LOAD, DOF_NAMES[i], float(target[i]),
                             float(band.upper[i] if target[i] > band.upper[i] else band.lower[i]),
                             band.action, float(self.runner.time_s), True)
                  for i in axes if not band.lower[i] <= target[i] <= band.upper[i]]
        if events:
            raise LimitViolation(events)

    def _budget(self, target: np.ndarray, axes: list[int]) -> np.ndarray:
        """How far the load axes' command may move in this step (m, rad): the factor times
        K̃_LL⁻¹·(f̃ᵗ − f̃) (Eq. 5.14 with G̃ = 1) for the step's load change, at least the
        floor, at most the cap."""
        s = self.settings
        if not axes:
            return np.zeros(0)
        change = target[axes] - self._last_f[axes]
        sub = self.stiffness[np.ix_(axes, axes)]
        try:
            predicted = np.abs(np.linalg.solve(sub, change))
        except np.linalg.LinAlgError:
            predicted = np.abs(change / np.diag(sub))
        floor = BUDGET_FLOOR_INCREMENTS * np.array(s.max_increment)[axes]
        cap = np.array(s.max_step_displacement)[axes]
        return np.minimum(cap, np.maximum(floor, s.displacement_budget_factor * predicted))

    def _within_budget(self, increment: np.ndarray, moved: np.ndarray, budget: np.ndarray,
                       axes: list[int], last: StepResult) -> np.ndarray:
        """The increment cut at the budget's edge; raises once an axis at its edge is
        asked to go further (the command stays where it is)."""
        wanted = moved + increment
        beyond = np.abs(wanted) > budget
        at_edge = np.abs(moved) >= budget * (1.0 - 1e-9)
        for k in np.flatnonzero(beyond & at_edge):
            axis = axes[k]
            raise SpecimenYielding(
                f"the specimen is yielding in {DOF_NAMES[axis]}: {_LOAD_NAMES[axis]} "
                f"{_load_text(axis, last.loads[axis])} after {_distance_text(axis, abs(moved[k]))} "
                f"(budget {_distance_text(axis, budget[k])}); holding")
        if not np.any(beyond):
            return increment
        return np.where(beyond, np.sign(wanted) * budget - moved, increment)

    def _check_tangent(self, ramps: list[StepResult], axes: list[int], soft: np.ndarray,
                       moved: np.ndarray) -> np.ndarray:
        """Count, per load axis, the iterative ramps in a row whose secant Δf_i/Δu_i
        (Eqs. 5.16-5.17 along the axis) fell below the fraction of the initial K_ii;
        raises at ``yield_iterations``. A ramp that moved the axis less than its noise
        floor measures nothing and leaves the count as it is."""
        s = self.settings
        du = ramps[-1].measured - ramps[-2].measured
        df = ramps[-1].loads - ramps[-2].loads
        soft = soft.copy()
        for k, axis in enumerate(axes):
            if abs(du[axis]) < s.noise_floor[axis]:
                continue
            ratio = df[axis] / du[axis] / self._initial_diagonal[axis]
            soft[k] = soft[k] + 1 if ratio < s.yield_stiffness_fraction else 0
            if soft[k] >= s.yield_iterations:
                raise SpecimenYielding(
                    f"the specimen is yielding in {DOF_NAMES[axis]}: tangent stiffness "
                    f"{_percent(ratio)} of the initial one; {_LOAD_NAMES[axis]} "
                    f"{_load_text(axis, ramps[-1].loads[axis])} after "
                    f"{_distance_text(axis, abs(moved[axis]))}; holding")
        return soft

    def _check_approach(self, worst: list[float], sent: list[np.ndarray], error: np.ndarray,
                        target: np.ndarray, axes: list[int]) -> None:
        """Raise when the worst load error (in tolerances, Eq. 5.18) is not
        ``stagnation_fraction`` smaller than ``stagnation_iterations`` ramps before,
        while the load axes' command moved more than ``STAGNATION_MOVE`` noise floors
        over those ramps (a smaller move is the box's resolution at work, not a runaway:
        the iteration cap ends such a step)."""
        s = self.settings
        n = s.stagnation_iterations
        if len(worst) <= n or worst[-1] < (1.0 - s.stagnation_fraction) * worst[-1 - n]:
            return
        moved = np.abs(sent[-1] - sent[-1 - n]) / np.array(s.noise_floor)[axes]
        if np.max(moved) <= STAGNATION_MOVE:
            return
        tolerance = np.array(s.load_tolerance)[axes]
        k = int(np.argmax(np.abs(error) / tolerance))
        axis = axes[k]
        raise LoadNotApproaching(
            f"the load is not approaching its target in {DOF_NAMES[axis]}: {_LOAD_NAMES[axis]} "
            f"{_load_text(axis, target[axis] - error[k])} against {_load_text(axis, target[axis])}, "
            f"{worst[-1]:.1f} tolerances off after {len(worst) - 1} iterations "
            f"({worst[-1 - n]:.1f} {n} iterations before); holding")
