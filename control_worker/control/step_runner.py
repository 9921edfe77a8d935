"""The controller of one box: the per-tick work, and blocking steps on top.

Every :meth:`StepRunner.tick`: read LVDTs, load cells and servo errors →
measured pose and loads (forward kinematics, Jacobian transpose) → limits →
the current activity's command (a ramp-hold step, auto-balance, ...) or the
held command → write, with the command change per tick capped. A limit trip
or an activity's failure freezes the command where it is (hold position),
ends the activity and raises. The control worker calls ``tick`` from its
fixed-rate loop; :meth:`StepRunner.run_step` and friends drive the ticks
themselves on the DAQ's clock (the virtual clock of the simulated box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from control_worker.control.auto_balance import AutoBalance, AutoBalanceSettings, AutoBalanceTimeout
from control_worker.control.function_generator import FunctionGenerator, FunctionSettings
from control_worker.control.ramp_hold import ConvergenceTimeout, RampHoldSettings, RampHoldStep
from control_worker.hardware.daq import Daq, Pressure
from control_worker.kinematics import Kinematics, as_pose
from control_worker.limits import LimitAction, LimitEvent, LimitKind, Limits, LimitViolation

# Largest command change per tick, m: 0.5 m/s at 1 kHz, far above any ramp the
# procedure generates, so it only ever catches a jump (a late tick, a bug).
MAX_COMMAND_STEP_M = 5e-4
_KIND_ORDER = tuple(LimitKind)


class ControllerStopped(RuntimeError):
    """The controller is stopped by a limit; reset before commanding again."""


class ControllerBusy(RuntimeError):
    """Another activity is in progress; one at a time."""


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


def limit_bits(events: list[LimitEvent]) -> int:
    """Bit k set when a limit of kind k (in :class:`LimitKind` order) tripped."""
    bits = 0
    for event in events:
        bits |= 1 << _KIND_ORDER.index(event.kind)
    return bits


class _StepActivity:
    """A ramp-hold step in progress, with what its result needs."""

    def __init__(self, step: RampHoldStep, target: np.ndarray, strokes: np.ndarray,
                 settings: RampHoldSettings, started_s: float):
        self.step, self.target, self.strokes = step, target, strokes
        self.settings, self.started_s = settings, started_s
        self.events: list[LimitEvent] = []

    @property
    def phase(self) -> str:
        return self.step.phase.value

    @property
    def done(self) -> bool:
        return self.step.done

    def update(self, time_s: float, strokes, forces, daq: Daq) -> list[float]:
        return self.step.update(time_s, strokes, forces)


class _BalanceActivity:
    """Auto-balance in progress (§5.4.1)."""

    phase = "balancing"

    def __init__(self, loop: AutoBalance, deadline_s: float):
        self.loop, self.deadline_s = loop, deadline_s

    @property
    def done(self) -> bool:
        return self.loop.balanced

    def update(self, time_s: float, strokes, forces, daq: Daq) -> list[float]:
        if time_s > self.deadline_s:
            s = self.loop.settings
            raise AutoBalanceTimeout(f"servo errors not within {s.window_m * 1e3:.4f} mm after "
                                     f"{s.timeout_s:g} s; pressure stays refused")
        return self.loop.update(daq.read_servo_errors())


class _FunctionActivity:
    """Function-generator motion; commands include the integrator constant (Eq. 5.5)."""

    phase = "function-generator"

    def __init__(self, generator: FunctionGenerator, kinematics: Kinematics, integrator):
        self.generator, self.kinematics = generator, kinematics
        self.integrator = integrator.tolist()
        self.cartesian = generator.settings.space == "cartesian"
        self.done = False
        self.target = generator.centre

    def update(self, time_s: float, strokes, forces, daq: Daq) -> list[float]:
        self.target = self.generator.value(time_s)
        self.done = self.generator.finished(time_s)
        targets = self.kinematics.inverse(self.target).tolist() if self.cartesian else self.target
        return [t + i for t, i in zip(targets, self.integrator)]


class StepRunner:
    """The controller of one box.

    Parameters
    ----------
    daq : Daq
    kinematics : Kinematics
        The controller's (nominal or calibrated) geometry and control point.
    limits : Limits
    settings : RampHoldSettings
        Defaults for steps that do not bring their own.
    """

    def __init__(self, daq: Daq, kinematics: Kinematics, limits: Limits,
                 settings: RampHoldSettings | None = None):
        self.daq, self.kinematics, self.limits = daq, kinematics, limits
        self.settings = settings or RampHoldSettings()
        self.time_s = 0.0
        self.stopped = False
        self.step_count = 0
        self.tick_count = 0
        # A box found pressurised (a restarted worker: the hydraulics outlived the
        # controller) keeps the command its DAQ still outputs, adopted below, so
        # it is as balanced as it was; from pressure off, auto-balance first.
        self.balanced = daq.pressure is not Pressure.OFF
        self.activity: _StepActivity | _BalanceActivity | _FunctionActivity | None = None
        self.last_result: StepResult | None = None
        strokes = daq.read_strokes()
        self.target_strokes = np.array(strokes)
        self.target_pose = kinematics.forward(strokes)
        # Whatever the DAQ outputs now: feedback + servo error. Nothing is written
        # until the first tick, so starting the controller never moves the box.
        self.command = list(map(float, np.add(strokes, daq.read_servo_errors())))
        self.integrator = np.array(self.command) - self.target_strokes
        self.measured = (list(strokes), [0.0] * 6, self.target_pose.tolist(), [0.0] * 6)
        self.limit_bits = 0

    @property
    def phase(self) -> str:
        """What the controller is doing: an activity's phase, or holding."""
        if self.activity is not None:
            return self.activity.phase
        return "stopped" if self.stopped else "idle"

    def reset(self) -> None:
        """Clear a STOP after the operator has dealt with its cause."""
        self.stopped = False

    # ---- safe start (§5.4.1) -----------------------------------------------------
    def start_auto_balance(self, settings: AutoBalanceSettings | None = None) -> None:
        """Begin bringing every servo error to its balanced value, pressure off."""
        settings = settings or AutoBalanceSettings()
        self._refuse_if_busy()
        if self.daq.pressure is not Pressure.OFF:
            raise PressureInterlock("auto-balance runs with hydraulic pressure off")
        self.balanced = False
        self.activity = _BalanceActivity(AutoBalance(self.command, settings),
                                         self.time_s + settings.timeout_s)

    def auto_balance(self, settings: AutoBalanceSettings | None = None) -> None:
        """Blocking auto-balance. Raises :class:`AutoBalanceTimeout` (pressure
        stays refused) if the errors do not settle. Afterwards the platform's
        present strokes are the target and the balance offset is the integrator
        constant, so the first ramp starts exactly at the balanced command."""
        self.start_auto_balance(settings)
        self._drive()

    def set_pressure(self, state: Pressure) -> None:
        """Switch hydraulic pressure; refused until auto-balanced (pressure off always works)."""
        state = Pressure(state)
        if state is not Pressure.OFF and self.daq.pressure is Pressure.OFF and not self.balanced:
            raise PressureInterlock("actuators are not auto-balanced; run auto-balance first")
        self.daq.set_pressure(state)
        if state is Pressure.OFF:
            self.balanced = False

    def set_kinematics(self, kinematics: Kinematics) -> None:
        """Adopt another geometry (e.g. a calibration); the platform does not move."""
        self._refuse_if_busy()
        self.kinematics = kinematics
        self.target_pose = kinematics.forward(self.target_strokes, guess=self.target_pose)

    # ---- one tick ----------------------------------------------------------------
    def tick(self) -> None:
        """One control period at ``self.time_s``: measure, check, command, write.

        Raises the activity's error or a :class:`LimitViolation` after freezing
        the command; the activity is then over.
        """
        daq = self.daq
        strokes, forces = daq.read_strokes(), daq.read_forces()
        pose = self.kinematics.tick_pose(strokes)
        loads = self.kinematics.tick_loads(forces)
        self.measured = (strokes, forces, pose, loads)
        events = self.limits.check_tick(strokes, forces, pose, loads, self.time_s)
        self.limit_bits = limit_bits(events)
        if events:
            self._trip(events)
        activity = self.activity
        if activity is None:
            command = self.command
        else:
            try:
                command = activity.update(self.time_s, strokes, forces, daq)
            except (ConvergenceTimeout, AutoBalanceTimeout):
                self._hold_here()
                daq.write_commands(self.command)
                raise
        capped = [c if abs(c - p) <= MAX_COMMAND_STEP_M else p + math.copysign(MAX_COMMAND_STEP_M, c - p)
                  for c, p in zip(command, self.command)]
        self.command = capped
        daq.write_commands(capped)
        self.tick_count += 1
        if activity is not None and activity.done:
            self.activity = None
            self._complete(activity)

    def _trip(self, events: list[LimitEvent]) -> None:
        """Act on this tick's trips; raise unless they only indicate."""
        if isinstance(self.activity, _StepActivity):
            self.activity.events += events
        stopping = [e for e in events if e.action is not LimitAction.INDICATE]
        if not stopping:
            return
        if any(e.action in (LimitAction.STOP, LimitAction.HYDRAULICS_OFF) for e in stopping):
            self.stopped = True
        if any(e.action is LimitAction.HYDRAULICS_OFF for e in stopping):
            self.set_pressure(Pressure.OFF)
        self._hold_here()
        self.daq.write_commands(self.command)          # freeze: hold position
        raise LimitViolation(events)

    def _complete(self, activity) -> None:
        if isinstance(activity, _FunctionActivity):
            if activity.cartesian:
                self.target_pose = np.array(activity.target)
                self.target_strokes = self.kinematics.inverse(self.target_pose)
            else:
                self.target_strokes = np.array(activity.target)
                self.target_pose = self.kinematics.forward(self.target_strokes, guess=self.target_pose)
            return
        if isinstance(activity, _BalanceActivity):
            self.target_strokes = np.array(self.daq.read_strokes())
            self.target_pose = self.kinematics.forward(self.target_strokes)
            self.integrator = np.array(self.command) - self.target_strokes
            self.balanced = True
            return
        step, settings, strokes = activity.step, activity.settings, activity.strokes
        self.step_count += 1
        self.target_pose, self.target_strokes = activity.target, strokes
        self.integrator = np.array(step.integrator)
        mean_strokes, mean_forces = (np.array(v) for v in step.hold_means())
        measured_pose = self.kinematics.forward(mean_strokes)
        self.last_result = StepResult(
            step=self.step_count, target=activity.target, target_strokes=strokes,
            measured=measured_pose,
            loads=self.kinematics.loads_to_cartesian(mean_forces, measured_pose),
            strokes=mean_strokes, forces=mean_forces, commands=np.array(self.command),
            iterations=step.iterations,
            converged=step.converged if settings.integrator else bool(np.all(
                np.abs(strokes - mean_strokes) <= np.array(settings.tolerance_m))),
            convergence_time_s=step.convergence_time_s,
            duration_s=self.time_s - activity.started_s, events=activity.events)

    # ---- blocking use, on the DAQ's clock ---------------------------------------------
    def _advance(self) -> None:
        self.tick()
        self.time_s = self.daq.tick()

    def _drive(self) -> None:
        while self.activity is not None:
            self._advance()

    def hold(self, ticks: int) -> None:
        """Keep the present command for ``ticks`` periods (limits still checked)."""
        self._refuse_if_busy()
        for _ in range(ticks):
            self._advance()

    def run_step(self, target_pose, settings: RampHoldSettings | None = None) -> StepResult:
        """Ramp to a Cartesian target, converge, hold; return the step's measurements."""
        self.start_step(target_pose, settings)
        self._drive()
        return self.last_result

    def run_stroke_step(self, target_strokes, settings: RampHoldSettings | None = None) -> StepResult:
        """The same in actuator space: a ramp-hold step to six stroke targets (m)."""
        self.start_stroke_step(target_strokes, settings)
        self._drive()
        return self.last_result

    # ---- starting a step ---------------------------------------------------------------
    def start_step(self, target_pose, settings: RampHoldSettings | None = None) -> None:
        """Begin a ramp-hold step to a Cartesian target (checked before any motion)."""
        target = as_pose(target_pose, "target")
        self._start(target, self.kinematics.inverse(target), settings or self.settings)

    def start_stroke_step(self, target_strokes, settings: RampHoldSettings | None = None) -> None:
        strokes = as_pose(target_strokes, "target strokes")
        # Strokes and their increments first: beyond them the pose may not exist.
        self.limits.check_target(self.target_pose, strokes, self.target_pose, self.target_strokes, self.time_s)
        target = self.kinematics.forward(strokes, guess=self.target_pose)
        self._start(target, strokes, settings or self.settings)

    def start_function(self, settings: FunctionSettings) -> None:
        """Begin a function-generator motion about the present target.

        The whole path is checked against the limits first. A non-zero offset
        is refused: ramp to the centre with a step first.
        """
        self._check_can_move()
        if any(settings.offset):
            raise ValueError("a function generator starts at its centre: ramp to the offset first")
        cartesian = settings.space == "cartesian"
        centre = self.target_pose if cartesian else self.target_strokes
        generator = FunctionGenerator(settings, centre, self.time_s)
        points = np.array(generator.samples())
        if cartesian:
            poses, strokes = points, self.kinematics.inverse_many(points)
        else:
            poses, strokes = np.array([self.kinematics.forward(p) for p in points]), points
        self.limits.check_path(poses, strokes, self.time_s)
        self.activity = _FunctionActivity(generator, self.kinematics, self.integrator)

    def run_function(self, settings: FunctionSettings) -> None:
        self.start_function(settings)
        self._drive()

    def _check_can_move(self) -> None:
        self._refuse_if_busy()
        if self.stopped:
            raise ControllerStopped("a limit stopped the controller; reset before the next step")
        if self.daq.pressure is Pressure.OFF:
            raise RuntimeError("hydraulic pressure is off; no motion is possible")

    def _refuse_if_busy(self) -> None:
        if self.activity is not None:
            raise ControllerBusy(f"the controller is busy ({self.activity.phase}); cancel it first")

    def cancel(self) -> None:
        """End the current activity where it is: the command holds."""
        self._hold_here()

    def _hold_here(self) -> None:
        """End the activity; the next ramp starts at the command now held.

        Eq. (5.1) starts a ramp at δl^t_{N−1} + δl^i: after an interrupted step
        the held command is that sum, so the target becomes command − δl^i
        (balancing: the target stays, the offset is the integrator constant).
        """
        activity, self.activity = self.activity, None
        if activity is None:
            return
        if isinstance(activity, _BalanceActivity):
            self.integrator = np.array(self.command) - self.target_strokes
            return
        self.target_strokes = np.array(self.command) - self.integrator
        self.target_pose = self.kinematics.forward(self.target_strokes, guess=self.target_pose)

    def _start(self, target: np.ndarray, strokes: np.ndarray, settings: RampHoldSettings) -> None:
        self._check_can_move()
        self.limits.check_target(target, strokes, self.target_pose, self.target_strokes, self.time_s)
        step = RampHoldStep(self.target_strokes, strokes, self.integrator, settings, self.time_s)
        self.activity = _StepActivity(step, target, strokes, settings, self.time_s)
