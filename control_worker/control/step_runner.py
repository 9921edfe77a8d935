"""The controller of one box: the per-tick work, and blocking steps on top.

Every :meth:`StepRunner.tick`: read LVDTs and load cells → actuator-space
limits (strokes, forces, readings that are not numbers, frozen channels,
following error) → measured pose and loads (forward kinematics, Jacobian
transpose) → Cartesian limits → the current activity's command (a ramp-hold
step, auto-balance, ...) or the held command → the command change capped at
the rated speed, the command checked against the stroke band → write.

A trip that is not ``indicate``, an activity's failure, or strokes that give
no pose end the activity and raise a :class:`StepFault`, after the command
has been set to hold position at the *measured* strokes plus the balanced
servo offset, with the integrator reset to that offset: nothing wound up
survives a fault. The control worker calls ``tick`` from its fixed-rate
loop; :meth:`StepRunner.run_step` and friends drive the ticks themselves on
the DAQ's clock (the virtual clock of the simulated box).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from control_worker.control.auto_balance import AutoBalance, AutoBalanceSettings, AutoBalanceTimeout
from control_worker.control.faults import StepFault, TrajectoryFault
from control_worker.control.function_generator import FunctionGenerator, FunctionSettings, StrokeDemand
from control_worker.control.ramp_hold import ConvergenceTimeout, RampHoldSettings, RampHoldStep
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES
from control_worker.hardware.daq import Daq, Pressure
from control_worker.kinematics import Kinematics, KinematicsError, as_pose
from control_worker.limits import LimitAction, LimitEvent, LimitKind, Limits, LimitViolation

__all__ = ["ControllerBusy", "ControllerStopped", "PressureInterlock", "StepFault", "StepResult",
           "StepRunner", "Trajectory", "TrajectoryFault", "limit_bits"]

# The command may change per tick by the rated speed times the tick period,
# with this margin: a piston cannot follow faster, so more is only a jump (a
# late tick, a bug) that would open the valve fully.
COMMAND_SPEED_MARGIN = 1.1

# A function generator may ask each actuator for this fraction of its rated speed
# at most (its steps: this speed for one tick). A function has no convergence
# phase: the lag of the proportional loop is what the specimen gets. At the rated
# speed the valve is fully open (the servo error 1/Kp, 1.25 mm in the simulation)
# with nothing left to correct the lag or the flow a load takes away
# (Q ∝ √(Ps − p_L)); at 0.9 the error is ~1.1 mm. That is under the 2 mm
# following-error bound of `Limits.for_geometry`, not under the presets' 0.8 mm:
# with those, a loaded function faster than ~16 mm/s trips the following error
# while it runs (a held box, not a distorted motion). A ramp-hold step may ask for the rated speed itself: its ramp is a
# transient the convergence phase corrects, and the per-tick cap (1.1 ×) does not
# bind at it.
FUNCTION_SPEED_MARGIN = 0.9

_KIND_ORDER = tuple(LimitKind)


class ControllerStopped(RuntimeError):
    """The controller is stopped, or a limit trip is latched; reset before commanding again."""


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
    """Bit k set when a limit of kind k (in :class:`LimitKind` order) is among ``events``
    (the runner publishes those latched now)."""
    bits = 0
    for event in events:
        bits |= 1 << _KIND_ORDER.index(event.kind)
    return bits


class _StepActivity:
    """A ramp-hold step in progress, with what its result needs."""

    def __init__(self, step: RampHoldStep, target: np.ndarray, strokes: np.ndarray,
                 settings: RampHoldSettings, started_s: float, start_pose: np.ndarray):
        self.step, self.target, self.strokes = step, target, strokes
        self.settings, self.started_s = settings, started_s
        self.events: list[LimitEvent] = []
        self._start_pose, self._span = start_pose.tolist(), (target - start_pose).tolist()

    @property
    def cartesian_command(self) -> list[float]:
        """The pose the ramp is at: the start pose advanced by the ramp's fraction (Eq. 5.1)."""
        f = self.step.ramp_fraction
        return [p + f * d for p, d in zip(self._start_pose, self._span)]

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
    cartesian_command = None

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

    @property
    def cartesian_command(self) -> list[float] | None:
        return list(self.target) if self.cartesian else None

    def update(self, time_s: float, strokes, forces, daq: Daq) -> list[float]:
        self.target = self.generator.value(time_s)
        self.done = self.generator.finished(time_s)
        targets = self.kinematics.inverse(self.target).tolist() if self.cartesian else self.target
        return [t + i for t, i in zip(targets, self.integrator)]


class Trajectory(Protocol):
    """A Cartesian path given one tick at a time (a continuous test): ``pose`` is asked once
    per tick with the tick's time and readings and answers the pose to command; it may raise
    :class:`TrajectoryFault` (the box holds). ``done`` once the path has ended. ``reference``
    is where the box should be this tick (the command may lead it); the digital integrator
    (Eq. 5.4, at ``integrator_gain_per_s``, its correction within ``integrator_limit_m`` per
    actuator) removes what the proportional loop leaves between the two in actuator space."""

    done: bool
    reference: list[float]
    integrator_gain_per_s: float
    integrator_limit_m: float

    def pose(self, time_s: float, measured: tuple) -> list[float]:
        """The pose to command this tick (m, rad); ``measured`` = (strokes, forces, pose, loads)."""


class _TrajectoryActivity:
    """A continuous test in progress: each tick's pose from its :class:`Trajectory`, its
    strokes (Eq. 4.9) plus the integrator (Eq. 5.5), as a function generator's; the integrator
    starts at what makes the first command the one held when the test began."""

    phase = "continuous"

    def __init__(self, trajectory: Trajectory, kinematics: Kinematics, runner: StepRunner):
        self.trajectory, self.kinematics, self.runner = trajectory, kinematics, runner
        # Bumpless: the first command is the one held now, whatever the path's start pose.
        self.integrator = np.array(runner.command, dtype=float) - kinematics.inverse(trajectory.reference)
        limit = trajectory.integrator_limit_m
        self._bounds = (self.integrator - limit, self.integrator + limit)
        self._gain_dt = trajectory.integrator_gain_per_s * runner.daq.period_s
        self.target = list(runner.target_pose)

    @property
    def done(self) -> bool:
        return self.trajectory.done

    @property
    def cartesian_command(self) -> list[float]:
        return list(self.target)

    def update(self, time_s: float, strokes, forces, daq: Daq) -> list[float]:
        trajectory = self.trajectory
        try:
            self.target = list(trajectory.pose(time_s, self.runner.measured))
        except StepFault:
            raise
        except Exception as exc:        # whatever else ends it, the box holds (the runner's StepFault path)
            raise TrajectoryFault(f"the continuous test failed: {type(exc).__name__}: {exc}; the box holds") \
                from exc
        if self._gain_dt > 0:                                                          # Eq. (5.4)
            error = self.kinematics.inverse(trajectory.reference) - np.asarray(strokes, dtype=float)
            self.integrator = np.clip(self.integrator + self._gain_dt * error, *self._bounds)
        return (self.kinematics.inverse(self.target) + self.integrator).tolist()      # Eq. (5.5)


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

    Attributes
    ----------
    servo_error : list of 6 floats
        Command written last tick − stroke read this tick, m.
    cartesian_command : list of 6 floats
        The pose the command corresponds to: the ramp's pose this tick (the
        start pose advanced by the half-sine fraction of Eq. 5.1), the
        Cartesian function generator's target, otherwise the target pose.
    substep : int
        Ticks since the current activity started (0 when idle).

    The three are updated every tick for the worker to publish.
    """

    def __init__(self, daq: Daq, kinematics: Kinematics, limits: Limits,
                 settings: RampHoldSettings | None = None):
        self.daq, self.kinematics = daq, kinematics
        self.limits = limits
        self.settings = settings or RampHoldSettings()
        self.time_s = 0.0
        self.stopped = False
        self.step_count = 0
        self.tick_count = 0
        self.substep = 0
        # A box found pressurised (a restarted worker: the hydraulics outlived the
        # controller) keeps the command its DAQ still outputs, adopted below, so
        # it is as balanced as it was; from pressure off, auto-balance first.
        self.balanced = daq.pressure is not Pressure.OFF
        self.activity: _StepActivity | _BalanceActivity | _FunctionActivity | _TrajectoryActivity | None = None
        self.last_result: StepResult | None = None
        strokes = daq.read_strokes()
        # Whatever the DAQ outputs now: feedback + servo error (where a reading is not a
        # number, the command the DAQ says it holds). Nothing is written until the first
        # tick, so starting the controller never moves the box.
        command = np.add(strokes, daq.read_servo_errors())
        if not np.all(np.isfinite(command)):
            held = getattr(daq, "read_commands", lambda: None)()
            if held is not None:
                command = np.where(np.isfinite(command), command, held)
        self.command = list(map(float, command))
        # A channel that reads no number is taken where its command is (a sensor trip holds it).
        self.target_strokes = np.where(np.isfinite(strokes), strokes, command)
        try:
            self.target_pose = kinematics.forward(self.target_strokes)
        except (KinematicsError, ValueError):
            self.target_pose = np.zeros(6)      # no pose: the first tick trips, the box holds
        self.integrator = np.array(self.command) - self.target_strokes
        # The servo error at valve null: the integrator constant a fault resets to.
        self.balance_offset = self.integrator.copy()
        self.servo_error = self.balance_offset.tolist()
        self.measured = (list(strokes), [0.0] * 6, self.target_pose.tolist(), [0.0] * 6)
        self.limit_bits = 0

    @property
    def limits(self) -> Limits:
        return self._limits

    @limits.setter
    def limits(self, limits: Limits) -> None:
        """Adopt limits; the per-tick command change follows their rated speed."""
        self._limits = limits
        period = self.daq.period_s
        self.max_command_step_m = [v * period * COMMAND_SPEED_MARGIN for v in limits.rated_speed_m_s]

    @property
    def cartesian_command(self) -> list[float]:
        """The pose the command corresponds to (m, rad); see the class docstring."""
        pose = None if self.activity is None else self.activity.cartesian_command
        return self.target_pose.tolist() if pose is None else pose

    @property
    def phase(self) -> str:
        """What the controller is doing: an activity's phase, or holding
        ("stopped" while a trip that refuses motion is latched: reset first)."""
        if self.activity is not None:
            return self.activity.phase
        return "stopped" if self.stopped or self.limits.latched else "idle"

    def reset(self) -> None:
        """Clear a STOP and the latched trips after the operator has dealt with
        their cause. Channels still out of band may then only move back in."""
        self.stopped = False
        self.limits.reset()

    # ---- safe start (§5.4.1) -----------------------------------------------------
    def start_auto_balance(self, settings: AutoBalanceSettings | None = None) -> None:
        """Begin bringing every servo error to its balanced value, pressure off."""
        settings = settings or AutoBalanceSettings()
        self._refuse_if_busy()
        if self.daq.pressure is not Pressure.OFF:
            raise PressureInterlock("auto-balance runs with hydraulic pressure off")
        self.balanced = False
        self._begin(_BalanceActivity(AutoBalance(self.command, settings), self.time_s + settings.timeout_s))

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

        Raises a :class:`StepFault` (a :class:`LimitViolation`, the activity's
        timeout) after setting the command to hold position; the activity is
        then over. A latched trip raises once: later ticks hold quietly.
        """
        daq, limits, time_s = self.daq, self._limits, self.time_s
        strokes, forces = daq.read_strokes(), daq.read_forces()
        pose, loads = self.measured[2:]
        self.measured = (strokes, forces, pose, loads)         # the pose follows if there is one
        self.servo_error = list(map(operator.sub, self.command, strokes))
        # With pressure off the pistons cannot follow anything: no following error
        # (a platform resting askew would otherwise trip before auto-balance runs).
        following = self.servo_error if daq.pressure is not Pressure.OFF else None
        events = limits.check_actuators(strokes, forces, following, time_s)
        if events:
            self._trip(events, strokes)
        if not math.isfinite(sum(strokes) + sum(forces)):
            self._no_pose([], strokes)           # a latched sensor trip: hold, no kinematics
            return
        try:
            pose = self.kinematics.tick_pose(strokes)
            loads = self.kinematics.tick_loads(forces)
        except (KinematicsError, ValueError) as exc:
            self._no_pose(limits.kinematics_fault(time_s), strokes, exc)
            return
        self.measured = (strokes, forces, pose, loads)
        events = limits.check_cartesian(pose, loads, time_s)
        if events:
            self._trip(events, strokes)
        activity = self.activity
        if activity is None:
            command = self.command
        else:
            try:
                command = activity.update(time_s, strokes, forces, daq)
            except AutoBalanceTimeout:
                self._hold_here()
                daq.write_commands(self.command)
                raise
            except StepFault:               # a convergence timeout, a trajectory's fault
                self._hold_measured(strokes)
                raise
            except (KinematicsError, ValueError) as exc:       # a target with no strokes or pose
                self._no_pose(limits.kinematics_fault(time_s), strokes, exc)
                return
            self.substep += 1
        caps = self.max_command_step_m
        capped = [c if abs(c - p) <= m else p + math.copysign(m, c - p)
                  for c, p, m in zip(command, self.command, caps)]
        checked, events = limits.check_commands(capped, time_s)
        if events:
            self._trip(events, strokes)
        self.limit_bits = limit_bits(limits.active)
        self.command = checked
        daq.write_commands(checked)
        self.tick_count += 1
        if activity is not None and activity.done:
            self.activity = None
            try:
                self._complete(activity)
            except (KinematicsError, ValueError) as exc:       # hold means with no pose
                self._no_pose(limits.kinematics_fault(time_s), strokes, exc)

    def _trip(self, events: list[LimitEvent], strokes) -> None:
        """Act on this tick's new trips; raise unless they only indicate."""
        self.limit_bits = limit_bits(self.limits.active)
        if isinstance(self.activity, _StepActivity):
            self.activity.events += events
        stopping = [e for e in events if e.action is not LimitAction.INDICATE]
        if not stopping:
            return
        if any(e.action in (LimitAction.STOP, LimitAction.HYDRAULICS_OFF) for e in stopping):
            self.stopped = True
        if any(e.action is LimitAction.HYDRAULICS_OFF for e in stopping):
            self.set_pressure(Pressure.OFF)
        self._hold_measured(strokes)
        raise LimitViolation(events)

    def _no_pose(self, events: list[LimitEvent], strokes, cause: Exception | None = None) -> None:
        """Strokes that give no pose: hold; a new trip raises, a latched one holds quietly."""
        self.limit_bits = limit_bits(self.limits.active)
        if not events:
            self.daq.write_commands(self.command)
            self.tick_count += 1
            return
        try:
            self._trip(events, strokes)
        except LimitViolation as exc:
            raise exc from cause

    def _hold_measured(self, strokes) -> None:
        """End the activity and hold the pistons where they are: command :=
        measured strokes + balanced servo offset (a channel that is not a
        number keeps its command), integrator := the offset, target := the
        measured strokes. A wound-up integrator dies here."""
        activity, self.activity = self.activity, None
        self.substep = 0
        if isinstance(activity, _BalanceActivity):
            self.integrator = np.array(self.command) - self.target_strokes
        else:
            self.command = [s + o if math.isfinite(s) else c
                            for s, o, c in zip(strokes, self.balance_offset.tolist(), self.command)]
            self.integrator = self.balance_offset.copy()
            self._retarget(np.array(self.command) - self.integrator)
        self.daq.write_commands(self.command)

    def _retarget(self, strokes: np.ndarray) -> None:
        """The held strokes become the target; the pose too, if the kinematics find one."""
        self.target_strokes = strokes
        try:
            self.target_pose = self.kinematics.forward(strokes, guess=self.target_pose)
        except (KinematicsError, ValueError):
            pass                        # no pose for these strokes: the last target pose stands

    def _complete(self, activity) -> None:
        self.substep = 0
        if isinstance(activity, _TrajectoryActivity):
            self.target_pose = np.array(activity.target)
            self.target_strokes = self.kinematics.inverse(self.target_pose)
            self.integrator = activity.integrator.copy()
            return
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
            self.balance_offset = self.integrator.copy()
            self.balanced = True
            return
        step, settings, strokes = activity.step, activity.settings, activity.strokes
        mean_strokes, mean_forces = (np.array(v) for v in step.hold_means())
        measured_pose = self.kinematics.forward(mean_strokes)
        self.step_count += 1
        self.target_pose, self.target_strokes = activity.target, strokes
        self.integrator = np.array(step.integrator)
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
        """Begin a ramp-hold step to a Cartesian target (checked before any motion:
        the limits, then the ramp's peak speed against the rated one, a ValueError)."""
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

        The whole path is checked against the limits first: the corners of its
        envelope and one period densely sampled (:meth:`FunctionGenerator.envelope`).
        Then its speed: a motion asking any actuator for more than
        :data:`FUNCTION_SPEED_MARGIN` of its rated speed, on its smooth parts or
        in a step within one tick (:meth:`FunctionGenerator.demand`), is refused
        with a ValueError naming the largest amplitude and frequency it could have
        (the per-tick command cap would otherwise distort it silently).
        A non-zero offset is refused: ramp to the centre with a step first.
        """
        self._check_can_move()
        if any(settings.offset):
            raise ValueError("a function generator starts at its centre: ramp to the offset first")
        cartesian = settings.space == "cartesian"
        centre = self.target_pose if cartesian else self.target_strokes
        generator = FunctionGenerator(settings, centre, self.time_s)
        points = np.array(generator.envelope())
        if cartesian:
            poses, strokes = points, self.kinematics.inverse_many(points)
        else:
            # Strokes first: beyond them the pose may not exist.
            self.limits.check_path([self.target_pose] * len(points), points, self.time_s)
            poses, strokes = np.array([self.kinematics.forward(p, guess=self.target_pose)
                                       for p in points]), points
        self.limits.check_path(poses, strokes, self.time_s)
        self._refuse_too_fast(generator, self.kinematics.inverse_many if cartesian else np.asarray)
        self._begin(_FunctionActivity(generator, self.kinematics, self.integrator))

    def _refuse_too_fast(self, generator: FunctionGenerator, strokes_of) -> None:
        """ValueError if the motion asks an actuator for more than the speed it may have."""
        allowed = FUNCTION_SPEED_MARGIN * np.array(self.limits.rated_speed_m_s)
        period = self.daq.period_s

        def ratios(demand: StrokeDemand) -> tuple[np.ndarray, np.ndarray]:
            """Asked / allowed per actuator: on the smooth parts, and in a step."""
            return np.array(demand.speed_m_s) / allowed, np.array(demand.step_m) / period / allowed

        demand = generator.demand(strokes_of)
        smooth, stepped = ratios(demand)
        worst = np.maximum(smooth, stepped)
        if np.all(worst <= 1.0):
            return
        # The amplitude that can be followed: speeds and steps scale with it (exactly
        # in actuator space; the kinematics' curvature is removed by iterating).
        scale = 1.0
        for _ in range(4):
            scale /= max(np.max(np.maximum(*ratios(generator.demand(strokes_of, scale)))), 1e-300)
        j = int(np.argmax(worst))
        name, rated = ACTUATOR_NAMES[j], self.limits.rated_speed_m_s[j]
        s = generator.settings
        names = DOF_NAMES if s.space == "cartesian" else ACTUATOR_NAMES
        asked = _amplitudes(s.amplitude, names, 1.0, math.floor)
        largest = _amplitudes(s.amplitude, names, scale, math.floor)
        frequencies = (f"{s.frequency_hz:g} to {s.end_frequency_hz:g} Hz" if s.shape == "sweep"
                       else f"{s.frequency_hz:g} Hz")
        others = [ACTUATOR_NAMES[k] for k in np.flatnonzero(worst > 1.0) if k != j]
        also = f"; also too fast: {', '.join(others)}" if others else ""
        if smooth[j] >= stepped[j]:
            f_scale = (1.0 / np.max(smooth)) if np.all(stepped <= 1.0) else None
            if f_scale is None:
                at_amplitude = f"at {asked} no frequency is slow enough (its steps do not depend on it)"
            elif s.shape == "sweep":
                at_amplitude = (f"at {asked} the sweep may run from {_sig(s.frequency_hz * f_scale, math.floor)} "
                                f"to {_sig(s.end_frequency_hz * f_scale, math.floor)} Hz")
            else:
                at_amplitude = f"at {asked} the highest frequency is {_sig(s.frequency_hz * f_scale, math.floor)} Hz"
            raise ValueError(
                f"function too fast for {name}: {_above(demand.speed_m_s[j] * 1e3, allowed[j] * 1e3)} mm/s peak, rated "
                f"{_sig(rated * 1e3)} mm/s (a function may ask {FUNCTION_SPEED_MARGIN:.0%} of it, "
                f"{_sig(allowed[j] * 1e3)} mm/s); at {frequencies} the largest amplitude is {largest}; "
                f"{at_amplitude}{also}")
        step = demand.step_m[j]
        what = {"edge": "a square wave's edges are steps",
                "flyback": "a ramp (sawtooth) falls back from its peak to its start in a step each period",
                "end": f"the motion ends off its centre (after {s.cycles:g} cycles) and returns to it "
                       "in a step"}
        advice = {"edge": "; use a triangle or a sine for more",
                  "flyback": "; use a triangle for more",
                  "end": "; or end it where the waveform is at zero (whole cycles, or half cycles of a "
                         "sine, triangle or sweep)"}
        # A square wave's or a ramp's last step is one of its own kind.
        kind = {"square": "edge", "ramp": "flyback"}.get(s.shape, demand.step_kind[j])
        raise ValueError(
            f"function too fast for {name}: {what[kind]}, here of {_sig(step * 1e3)} mm in one "
            f"{_sig(period * 1e3)} ms tick ({_sig(step / period * 1e3)} mm/s), rated {_sig(rated * 1e3)} mm/s; "
            f"a step is followed only as fast as the rated speed allows, so the box would not move as "
            f"planned. At any frequency the largest amplitude is {largest}{advice[kind]}{also}")

    def start_trajectory(self, trajectory: Trajectory) -> None:
        """Begin a continuous test: every tick commands the pose ``trajectory`` gives (its own
        targets checked by it against :attr:`limits`; every command is capped at the rated
        speed and checked against the stroke band, every reading against the limits, as for
        any motion). It ends when ``trajectory.done``; a :class:`TrajectoryFault` holds the box."""
        self._check_can_move()
        self._begin(_TrajectoryActivity(trajectory, self.kinematics, self))

    def run_function(self, settings: FunctionSettings) -> None:
        self.start_function(settings)
        self._drive()

    def _check_can_move(self) -> None:
        self._refuse_if_busy()
        if self.stopped:
            raise ControllerStopped("a limit stopped the controller; reset before the next step")
        latched = self.limits.latched
        if latched:
            raise ControllerStopped("a limit trip is latched; reset before the next step: "
                                    + "; ".join(e.describe() for e in latched))
        if self.daq.pressure is Pressure.OFF:
            raise RuntimeError("hydraulic pressure is off; no motion is possible")

    def _refuse_if_busy(self) -> None:
        if self.activity is not None:
            raise ControllerBusy(f"the controller is busy ({self.activity.phase}); cancel it first")

    def cancel(self) -> None:
        """End the current activity and hold where the pistons are (see :meth:`hold_measured`);
        with no activity nothing changes (the command holds where the last one converged)."""
        if self.activity is not None:
            self.hold_measured()

    def hold_measured(self) -> None:
        """Hold at the measured strokes: command := last strokes read + the balanced
        servo offset, integrator := that offset, target := those strokes, written at
        once; any activity ends (auto-balance keeps its own command: pressure is off).
        Whatever a stalled or interrupted motion wound up into the command dies here."""
        if isinstance(self.activity, _BalanceActivity):
            self._hold_here()
            return
        self._hold_measured(self.measured[0])

    def _hold_here(self) -> None:
        """End the activity; the next ramp starts at the command now held.

        Eq. (5.1) starts a ramp at δl^t_{N−1} + δl^i: after an interrupted step
        the held command is that sum, so the target becomes command − δl^i
        (balancing: the target stays, the offset is the integrator constant).
        The integrator is bounded by its clamp, so a cancel holds nothing wound up.
        """
        activity, self.activity = self.activity, None
        self.substep = 0
        if activity is None:
            return
        if isinstance(activity, _BalanceActivity):
            self.integrator = np.array(self.command) - self.target_strokes
            return
        self._retarget(np.array(self.command) - self.integrator)

    def _begin(self, activity) -> None:
        self.activity, self.substep = activity, 0

    def _start(self, target: np.ndarray, strokes: np.ndarray, settings: RampHoldSettings) -> None:
        self._check_can_move()
        self.limits.check_target(target, strokes, self.target_pose, self.target_strokes, self.time_s)
        self._refuse_too_fast_ramp(strokes, settings.ramp_time_s)
        step = RampHoldStep(self.target_strokes, strokes, self.integrator, settings, self.time_s,
                            self.kinematics.geometry.force_capacity_n.tolist())
        self._begin(_StepActivity(step, target, strokes, settings, self.time_s, self.target_pose))

    def check_steps(self, targets, settings: RampHoldSettings | None = None) -> None:
        """Refuse, before any motion, a sequence of Cartesian step targets (a playlist)
        any of whose steps is out of bounds or too fast at its ramp time, each checked
        from the one before it as it will run."""
        settings = settings or self.settings
        pose, strokes = self.target_pose, self.target_strokes
        for target in targets:
            target = as_pose(target, "target")
            target_strokes = self.kinematics.inverse(target)
            self.limits.check_target(target, target_strokes, pose, strokes, self.time_s)
            self._refuse_too_fast_ramp(target_strokes, settings.ramp_time_s, strokes)
            pose, strokes = target, target_strokes

    def _refuse_too_fast_ramp(self, strokes: np.ndarray, ramp_time_s: float, start=None) -> None:
        """ValueError if the half-sine ramp (Eq. 5.1) from the present target strokes
        asks an actuator for more than its rated speed: its peak is π/2·|Δ|/T_R."""
        span = np.abs(np.asarray(strokes, dtype=float) - (self.target_strokes if start is None else start))
        rated = np.array(self.limits.rated_speed_m_s)
        peak = 0.5 * math.pi * span / ramp_time_s
        if np.all(peak <= rated):
            return
        j = int(np.argmax(peak / rated))
        shortest = float(np.max(0.5 * math.pi * span / rated))
        raise ValueError(
            f"ramp too fast for {ACTUATOR_NAMES[j]}: {_above(peak[j] * 1e3, rated[j] * 1e3)} mm/s peak (π/2 × "
            f"{_sig(span[j] * 1e3)} mm over {ramp_time_s:g} s), rated {_sig(rated[j] * 1e3)} mm/s; "
            f"the shortest ramp time the box can follow is {_sig(shortest, math.ceil)} s")


def _sig(value: float, rounding=round, digits: int = 3) -> str:
    """``value`` to ``digits`` significant digits, rounded by ``rounding``
    (math.floor for a largest value allowed, math.ceil for a smallest)."""
    if not math.isfinite(value) or value == 0:
        return f"{value:g}"
    quantum = 10.0 ** (math.floor(math.log10(abs(value))) - digits + 1)
    rounded = rounding(value / quantum) * quantum
    return f"{rounded:.0f}" if abs(rounded) >= 10 ** digits else f"{rounded:.{digits}g}"


def _above(value: float, bound: float) -> str:
    """``value`` (> ``bound``) to 3 significant digits, more if needed to show it above."""
    for digits in range(3, 7):
        text = _sig(value, round, digits)
        if float(text) > bound:
            return text
    return _sig(value, math.ceil, 6)


def _amplitudes(amplitude, names, scale: float, rounding) -> str:
    """"x ±0.716 mm, rz ±1.2 mrad": the moving axes of an amplitude times ``scale``."""
    parts = []
    for name, a in zip(names, amplitude):
        if a != 0.0:
            rotation = name in ("rx", "ry", "rz")
            parts.append(f"{name} ±{_sig(abs(a) * scale * 1e3, rounding)} {'mrad' if rotation else 'mm'}")
    return ", ".join(parts)
