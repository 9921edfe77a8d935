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
    iterative: RampHoldSettings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5)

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
        if np.all(np.abs(du) < np.array(self.settings.noise_floor)):
            self.skipped_updates += 1
            return False
        k = self.stiffness
        updated = k + np.outer(df - k @ du, du) / (du @ du)
        lower, upper = self.settings.stiffness_bounds
        diagonal = np.clip(np.diag(updated), lower * self._initial_diagonal,
                           upper * self._initial_diagonal)
        np.fill_diagonal(updated, diagonal)
        if not np.all(np.isfinite(updated)):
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
        """
        target = as_pose(target, "target")
        modes = parse_modes(modes)
        axes = [i for i, m in enumerate(modes) if m is ControlMode.LOAD]
        shown = [i for i in range(6) if i not in axes]
        s = self.settings
        if self._last_u is None:
            # Baseline for the first Broyden increment: a zero-length ramp where the box is.
            baseline = yield self.command.copy(), s.iterative
            self._last_u, self._last_f = baseline.measured, baseline.loads
        command = self.command.copy()
        command[shown] = target[shown]                                   # Eqs. (5.7), (5.8)
        predictor = self.predictor if axes else None
        if predictor is not None:
            command[axes] += predictor.directional(self.stiffness, target, self._last_u,
                                                   self._last_f, axes)
        ramps = [(yield command.copy(), s.directional)]
        updates = int(self._update_stiffness(ramps[-1]))                 # Eq. (5.9)
        if predictor is not None:
            predictor.directional_done(self.stiffness, ramps[-1].measured, axes)
        tolerance = np.array(s.load_tolerance)[axes]
        iterations = 0
        while True:
            error = target[axes] - ramps[-1].loads[axes]
            if np.all(np.abs(error) <= tolerance):                       # Eq. (5.18)
                break
            if iterations == s.max_iterations:
                self.command = command
                worst = int(np.argmax(np.abs(error) / tolerance))
                raise MixedModeNotConverged(
                    f"load on {DOF_NAMES[axes[worst]]} still {error[worst]:+.1f} from target "
                    f"after {iterations} iterations (tolerance {tolerance[worst]:g}); holding")
            increment = self._increment(error, axes)                     # Eq. (5.14)
            command[axes] += increment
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
