"""Run ramp-hold steps on a DAQ: the per-tick loop of the controller.

Every tick: read LVDTs and load cells → measured pose and loads (forward
kinematics, Jacobian transpose) → limits → ramp-hold command → write, with the
command change per tick capped. A limit trip or a convergence timeout freezes
the command where it is (hold position) and ends the step with an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control_worker.control.auto_balance import AutoBalance, AutoBalanceSettings, AutoBalanceTimeout
from control_worker.control.ramp_hold import ConvergenceTimeout, RampHoldSettings, RampHoldStep
from control_worker.hardware.daq import Daq, Pressure
from control_worker.kinematics import Kinematics, as_pose
from control_worker.limits import LimitAction, LimitEvent, Limits, LimitViolation

# Largest command change per tick, m: 0.5 m/s at 1 kHz, far above any ramp the
# procedure generates, so it only ever catches a jump (a late tick, a bug).
MAX_COMMAND_STEP_M = 5e-4


class ControllerStopped(RuntimeError):
    """The controller is stopped by a limit; reset before commanding again."""


class PressureInterlock(RuntimeError):
    """Pressure refused: the actuators are not auto-balanced (§5.4.1)."""


@dataclass
class StepResult:
    """What one ramp-hold step returns (SI units)."""

    step: int
    target: np.ndarray            # Cartesian target pose
    target_strokes: np.ndarray
    measured: np.ndarray          # pose from the hold-averaged strokes
    loads: np.ndarray             # [Fx..Mz] from the hold-averaged forces
    strokes: np.ndarray           # hold-averaged LVDTs
    forces: np.ndarray            # hold-averaged load cells
    commands: np.ndarray          # final actuator commands
    iterations: int               # integrator updates in the convergence phase
    converged: bool               # every stroke within tolerance before the hold
    convergence_time_s: float
    duration_s: float
    events: list[LimitEvent] = field(default_factory=list)

    @property
    def error(self) -> np.ndarray:
        return self.target - self.measured

    def to_dict(self) -> dict:
        return {
            "step": self.step, "target": self.target.tolist(), "measured": self.measured.tolist(),
            "error": self.error.tolist(), "loads": self.loads.tolist(),
            "target_strokes": self.target_strokes.tolist(), "strokes": self.strokes.tolist(),
            "forces": self.forces.tolist(), "commands": self.commands.tolist(),
            "iterations": self.iterations, "converged": self.converged,
            "convergence_time_s": self.convergence_time_s, "duration_s": self.duration_s,
            "events": [e.to_dict() for e in self.events],
        }


class StepRunner:
    """Drives one box through ramp-hold steps.

    Parameters
    ----------
    daq : Daq
    kinematics : Kinematics
        The controller's (nominal or calibrated) geometry and control point.
    limits : Limits
    settings : RampHoldSettings
    """

    def __init__(self, daq: Daq, kinematics: Kinematics, limits: Limits,
                 settings: RampHoldSettings | None = None):
        self.daq, self.kinematics, self.limits = daq, kinematics, limits
        self.settings = settings or RampHoldSettings()
        self.time_s = 0.0
        self.stopped = False
        self.step_count = 0
        self.tick_count = 0
        self.balanced = False
        strokes = daq.read_strokes()
        self.target_strokes = np.array(strokes)
        self.target_pose = kinematics.forward(strokes)
        # Whatever the DAQ outputs now: feedback + servo error. Nothing is written
        # until auto-balance, so starting the controller never moves the box.
        self.command = list(map(float, np.add(strokes, daq.read_servo_errors())))
        self.integrator = np.array(self.command) - self.target_strokes

    def reset(self) -> None:
        """Clear a STOP after the operator has dealt with its cause."""
        self.stopped = False

    # ---- safe start (§5.4.1) -----------------------------------------------------
    def auto_balance(self, settings: AutoBalanceSettings | None = None) -> None:
        """Bring every servo error to its balanced value with pressure off.

        Raises :class:`AutoBalanceTimeout` (pressure stays refused) if the errors
        do not settle. Afterwards the platform's present strokes are the target
        and the balance offset is the integrator constant, so the first ramp
        starts exactly at the balanced command.
        """
        settings = settings or AutoBalanceSettings()
        if self.daq.pressure is not Pressure.OFF:
            raise PressureInterlock("auto-balance runs with hydraulic pressure off")
        loop = AutoBalance(self.command, settings)
        deadline = self.time_s + settings.timeout_s
        while not loop.balanced:
            if self.time_s > deadline:
                self.balanced = False
                raise AutoBalanceTimeout(
                    f"servo errors not within {settings.window_m * 1e3:.4f} mm after "
                    f"{settings.timeout_s:g} s; pressure stays refused")
            strokes, forces, pose, loads = self._measure()
            self._trip(self.limits.check_tick(strokes, forces, pose, loads, self.time_s))
            self._write(loop.update(self.daq.read_servo_errors()))
        self.target_strokes = np.array(self.daq.read_strokes())
        self.target_pose = self.kinematics.forward(self.target_strokes)
        self.integrator = np.array(self.command) - self.target_strokes
        self.balanced = True

    def set_pressure(self, state: Pressure) -> None:
        """Switch hydraulic pressure; refused until auto-balanced (pressure off always works)."""
        state = Pressure(state)
        if state is not Pressure.OFF and self.daq.pressure is Pressure.OFF and not self.balanced:
            raise PressureInterlock("actuators are not auto-balanced; run auto-balance first")
        self.daq.set_pressure(state)
        if state is Pressure.OFF:
            self.balanced = False

    # ---- one tick ----------------------------------------------------------------
    def _measure(self):
        strokes = self.daq.read_strokes()
        forces = self.daq.read_forces()
        pose = self.kinematics.forward(strokes)
        return strokes, forces, pose, self.kinematics.tick_loads(forces)

    def _write(self, command: list[float]) -> None:
        capped = [c if abs(c - p) <= MAX_COMMAND_STEP_M else p + math.copysign(MAX_COMMAND_STEP_M, c - p)
                  for c, p in zip(command, self.command)]
        self.command = capped
        self.daq.write_commands(capped)
        self.time_s = self.daq.tick()
        self.tick_count += 1

    def hold(self, ticks: int) -> None:
        """Keep the present command for ``ticks`` periods (limits still checked)."""
        for _ in range(ticks):
            strokes, forces, pose, loads = self._measure()
            self._trip(self.limits.check_tick(strokes, forces, pose, loads, self.time_s))
            self._write(self.command)

    def _trip(self, events: list[LimitEvent]) -> list[LimitEvent]:
        """Act on this tick's trips; raise unless they only indicate."""
        stopping = [e for e in events if e.action is not LimitAction.INDICATE]
        if not stopping:
            return events
        if any(e.action in (LimitAction.STOP, LimitAction.HYDRAULICS_OFF) for e in stopping):
            self.stopped = True
        if any(e.action is LimitAction.HYDRAULICS_OFF for e in stopping):
            self.set_pressure(Pressure.OFF)
        self.daq.write_commands(self.command)          # freeze: hold position
        raise LimitViolation(events)

    def set_kinematics(self, kinematics: Kinematics) -> None:
        """Adopt another geometry (e.g. a calibration); the platform does not move."""
        self.kinematics = kinematics
        self.target_pose = kinematics.forward(self.target_strokes, guess=self.target_pose)

    # ---- one step ----------------------------------------------------------------
    def run_step(self, target_pose, settings: RampHoldSettings | None = None) -> StepResult:
        """Ramp to a Cartesian target, converge, hold; return the step's measurements."""
        target = as_pose(target_pose, "target")
        return self._run(target, self.kinematics.inverse(target), settings or self.settings)

    def run_stroke_step(self, target_strokes, settings: RampHoldSettings | None = None) -> StepResult:
        """The same in actuator space: a ramp-hold step to six stroke targets (m)."""
        strokes = as_pose(target_strokes, "target strokes")
        target = self.kinematics.forward(strokes, guess=self.target_pose)
        return self._run(target, strokes, settings or self.settings)

    def _run(self, target: np.ndarray, strokes: np.ndarray, settings: RampHoldSettings) -> StepResult:
        if self.stopped:
            raise ControllerStopped("a limit stopped the controller; reset before the next step")
        if self.daq.pressure is Pressure.OFF:
            raise RuntimeError("hydraulic pressure is off; no motion is possible")
        self.limits.check_target(target, strokes, self.target_pose, self.target_strokes, self.time_s)
        step = RampHoldStep(self.target_strokes, strokes, self.integrator, settings, self.time_s)
        started, events = self.time_s, []
        while not step.done:
            measured, forces, pose, loads = self._measure()
            events += self._trip(self.limits.check_tick(measured, forces, pose, loads, self.time_s))
            try:
                command = step.update(self.time_s, measured, forces)
            except ConvergenceTimeout:
                self.daq.write_commands(self.command)
                raise
            self._write(command)
        self.step_count += 1
        self.target_pose, self.target_strokes = target, strokes
        self.integrator = np.array(step.integrator)
        mean_strokes, mean_forces = (np.array(v) for v in step.hold_means())
        measured_pose = self.kinematics.forward(mean_strokes)
        return StepResult(
            step=self.step_count, target=target, target_strokes=strokes, measured=measured_pose,
            loads=self.kinematics.loads_to_cartesian(mean_forces, measured_pose),
            strokes=mean_strokes, forces=mean_forces, commands=np.array(self.command),
            iterations=step.iterations,
            converged=step.converged if settings.integrator else bool(np.all(
                np.abs(strokes - mean_strokes) <= np.array(settings.tolerance_m))),
            convergence_time_s=step.convergence_time_s, duration_s=self.time_s - started,
            events=events)
