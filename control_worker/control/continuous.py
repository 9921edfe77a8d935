"""Continuous testing: the box follows one trajectory through a run's targets and never stops.

A ramp-hold test (§5.2) stops at every target: ramp, converge, hold, average. A
continuous test (report §2.3.3: Magonette 2001, Mosqueda 2003; real time: Nakashima
1992, Horiuchi 1996) moves through the targets at a fixed rate instead, one target
every ``ticks_per_step`` ticks (the model's Δt times the time scale), while the
next is being computed:

- **predictor-corrector** (:class:`PredictorCorrector`, after Mosqueda's
  event-driven scheme): while the next target is not known the path is the
  quadratic through the last three targets, extrapolated (its excursion from the
  last target bounded by 1.5 times the last increment's pace); once it is known, the
  quadratic through the last two and the new one, blended from where the
  extrapolation had got to so the path does not jump, reaching the target at the
  end of its interval. A target that comes late (past ``late_phase`` of the
  interval) makes the path slow down, never stop: the phase advances at a speed
  that falls each tick to ``min_speed``; a late target still gets at least
  ``min_correction`` of an interval to be reached. Past ``max_overrun`` intervals
  the extrapolation would leave the targets' neighbourhood: the path waits there,
  and a target later than ``max_wait_s`` holds the box (:class:`TrajectoryFault`).
- **the sample at the instant**: when the path reaches a target, the measured
  pose and loads are interpolated between the two ticks around that instant
  (:class:`Sample`).
- **the held loads** (:class:`ContinuousLoadLoop`: Eqs. 5.7-5.20 without holds):
  the load-controlled DOFs follow a continuous loop on the measured loads,
  ũ_L += K̃_LL⁻¹·g·Δt·(f̃ᵗ − f̃ᵐ) every tick (Eq. 5.14 with G̃ = g·Δt), K̃
  Broyden-updated at every sample (Eqs. 5.9-5.12, the increments between
  samples); optionally (``load_feedforward``) minus K̃_LL⁻¹·K̃_LD·Δũ_D, the load
  the displacement DOFs' motion this tick would change (Eq. 5.8's coupling). A load axis that moves more than the mixed-mode
  ``max_step_displacement`` within one interval holds the box
  (:class:`~control_worker.control.mixed_mode.SpecimenYielding`): a yielding specimen
  is not pushed across its stroke.
- **delay compensation** (Horiuchi 1996): the box's measured pose lags its command
  by the servo's delay τ (the proportional loop, the oil column, the masses; the
  tick that carries the command). :class:`DelayEstimator` measures τ continuously
  from the command and the measured pose, τ ≈ Σ(c − m)·ċ / Σċ² (a lag τ makes
  m(t) = c(t − τ) ≈ c − τ·ċ), over the displacement DOFs that move, with a
  forgetting time. With compensation on, the command is the path's polynomial
  evaluated τ ahead (the measured τ, or a fixed one), so the measured pose is on
  the path at its instant.

The trajectory is a :class:`~control_worker.control.step_runner.Trajectory`: the
runner commands its pose every tick, capped at the rated speed and checked against
the limits as any motion; every target is checked against the limits when it is
posted (:meth:`ContinuousTest.post_target`), before the path heads for it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from control_worker.control.faults import TrajectoryFault
from control_worker.control.mixed_mode import (ControlMode, MixedModeSettings, SpecimenYielding, broyden_update,
                                               parse_modes)
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import DOF_NAMES
from control_worker.kinematics import as_pose

#: A path extrapolating with no next target moves from the last at most this many times as
#: fast as the last increment came.
PREDICTION_GROWTH = 1.5
#: The quadratic through three targets moves at up to about this many times its mean speed.
PATH_SPEED_FACTOR = 1.5
#: The largest delay compensated, s.
MAX_DELAY_S = 0.1

__all__ = ["ContinuousLoadLoop", "ContinuousSettings", "ContinuousTest", "DelayEstimator", "PredictorCorrector",
           "Sample", "TrajectoryFault"]


class ContinuousSettings(BaseModel):
    """How a continuous test moves (SI units; phases in intervals, one interval = one target)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    time_scale: float = Field(10.0, ge=1.0, le=100.0,
                              description="test time / model time: 1 is real time, 10 ten times slower")
    late_phase: float = Field(0.8, gt=0.0, le=1.0,
                              description="past this fraction of an interval with no next target the path slows")
    slowdown: float = Field(0.9, gt=0.0, lt=1.0, description="the speed's factor each late tick")
    min_speed: float = Field(0.05, gt=0.0, le=1.0, description="the slowest a late path goes, of its speed")
    min_correction: float = Field(0.25, gt=0.0, le=1.0,
                                  description="a late target is reached at least this much of an interval on")
    max_overrun: float = Field(0.5, ge=0.0, le=1.0,
                               description="the path extrapolates at most this far past a target's due instant")
    max_wait_s: float = Field(2.0, gt=0.0, le=60.0,
                              description="a next target later than this (test time) holds the box")
    delay_compensation: bool = Field(True, description="command the path τ ahead of itself (Horiuchi 1996)")
    delay_s: float | None = Field(None, ge=0.0, le=0.2,
                                  description="a fixed τ to compensate, s; None: the delay measured as the test runs")
    delay_window_s: float = Field(1.0, gt=0.0, le=30.0, description="the delay estimate's forgetting time, test s")
    integrator_gain_per_s: float = Field(
        30.0, ge=0.0, le=50.0, description="G_I of the digital integrator on the path (Eq. 5.4), 1/s; 0: off")
    integrator_limit_m: float = Field(1e-3, gt=0.0, le=5e-3,
                                      description="the integrator's correction per actuator at most, m")
    load_rate_per_s: float = Field(30.0, gt=0.0, le=50.0,
                                   description="g: the load loop's rate, 1/s (its time constant 1/g)")
    load_feedforward: bool = Field(
        False, description="add −K̃_LD·Δũ_D to the load loop (Eq. 5.8's coupling as a feed-forward); off by "
                           "default: on the RC pier the coupling is P-Δ, quadratic in the drift, and a K̃ "
                           "learnt from small noisy increments made the held axial load worse (hybrid.md)")


def _lagrange(points: tuple, values: tuple, s: float):
    """The polynomial through ``(points[i], values[i])`` at ``s`` (values: arrays)."""
    total = 0.0
    for i, (si, vi) in enumerate(zip(points, values)):
        weight = 1.0
        for j, sj in enumerate(points):
            if j != i:
                weight *= (s - sj) / (si - sj)
        total = total + weight * vi
    return total


class PredictorCorrector:
    """The path through a sequence of targets, one interval each (see the module docstring).

    Parameters
    ----------
    start : array_like
        Where the path starts (the first target's predecessor, at rest).
    ticks_per_step : float
        Ticks per interval at full speed (≥ 1, need not be whole).
    settings : ContinuousSettings
    """

    def __init__(self, start, ticks_per_step: float, settings: ContinuousSettings):
        if not ticks_per_step >= 1.0:
            raise ValueError(f"an interval needs at least one tick, not {ticks_per_step:g}")
        start = np.array(start, dtype=float)
        self.settings = settings
        self.ticks_per_step = float(ticks_per_step)
        self._history = deque([start, start, start], maxlen=3)     # x_{k-2}, x_{k-1}, x_k
        self._next: np.ndarray | None = None                       # x_{k+1} once posted
        self.phase = 0.0
        self.speed = 1.0
        self._end = 1.0
        self._blend_from = 0.0                                     # phase the target arrived at
        self._blend = np.zeros_like(start)                         # the jump the blend removes
        self.late_ticks = 0                                        # ticks run slowed, in all
        self.waited_ticks = 0                                      # ticks since the next target was due

    @property
    def known(self) -> bool:
        """The next target is posted."""
        return self._next is not None

    @property
    def last_target(self) -> np.ndarray:
        """x_k, the target last reached (the start before the first)."""
        return self._history[-1]

    def post(self, target) -> None:
        """x_{k+1}; from now the path heads for it. ValueError if one is already posted."""
        if self._next is not None:
            raise ValueError("the next target is already posted: wait until it is reached")
        target = np.array(target, dtype=float)
        here = self.value(self.phase)
        self._next = target
        self._end = max(1.0, self.phase + self.settings.min_correction)
        self._blend_from = self.phase
        self._blend = np.zeros_like(here)            # so that value() below is the bare polynomial
        self._blend = here - self.value(self.phase)

    def value(self, phase: float) -> np.ndarray:
        """The path at ``phase`` of the present interval (may be past its end: extrapolated)."""
        x2, x1, x0 = self._history
        if self._next is None:
            # The quadratic's excursion from x_k is bounded by PREDICTION_GROWTH times the last
            # increment's pace: from rest (0, 0, then a step) it would reach 3 steps past x_k
            # by the end of the interval, 4.4 by the end of the overrun, with nobody behind it.
            guess = _lagrange((-2.0, -1.0, 0.0), (x2, x1, x0), phase)
            bound = PREDICTION_GROWTH * np.abs(x0 - x1) * max(phase, 0.0)
            return x0 + np.clip(guess - x0, -bound, bound)
        end = self._end
        path = _lagrange((-1.0, 0.0, end), (x1, x0, self._next), phase)
        if phase < end:
            path = path + self._blend * (end - phase) / (end - self._blend_from)
        return path

    def advance(self) -> float | None:
        """One tick of the path; when it reached the posted target during this tick, how long
        before this tick it did, in ticks (0 ≤ over < 1), else None. Once reached, the target
        is x_k and the phase runs on into the next interval."""
        s = self.settings
        if self._next is None and self.phase >= s.late_phase:
            self.speed = max(s.min_speed, self.speed * s.slowdown)
            self.late_ticks += 1
        else:
            self.speed = 1.0
        if self._next is None and self.phase >= 1.0:
            self.waited_ticks += 1
        step = self.speed / self.ticks_per_step
        if self._next is None:
            self.phase = min(self.phase + step, 1.0 + s.max_overrun)
            return None
        self.phase += step
        if self.phase < self._end:
            return None
        over = (self.phase - self._end) / step                      # the part of the tick past the instant
        self._history.append(self._next)
        self._next = None
        self.phase -= self._end
        self._end, self._blend_from = 1.0, 0.0
        self._blend = np.zeros_like(self._blend)
        self.waited_ticks = 0
        return over

    def rate(self, period_s: float) -> np.ndarray:
        """The path's velocity now, per second of test time at the present speed (a central
        difference of :meth:`value` over a hundredth of an interval)."""
        h = 0.005
        per_phase = (self.value(self.phase + h) - self.value(self.phase - h)) / (2 * h)
        return per_phase * self.speed / (self.ticks_per_step * period_s)


class DelayEstimator:
    """τ, the lag of a measured signal behind a reference, measured as it runs.

    Per channel, the least-squares fit of r − m = b + a·r + τ·ṙ over every tick, with
    sums that forget over ``window_s``: a lag τ makes m(t) = r(t − τ) ≈ r − τ·ṙ, and
    the bias b and the in-phase part a (an offset; a compliance that shortens the
    motion under load, which the digital integrator then works off) are fitted beside
    it so that neither is taken for a lag. Channels are normalised by ``scale`` and
    summed. None until the reference has moved.
    """

    def __init__(self, period_s: float, window_s: float, scale):
        self.period_s = period_s
        self._keep = math.exp(-period_s / window_s)
        self._scale = np.asarray(scale, dtype=float)
        self._last: np.ndarray | None = None
        self._normal = np.zeros((3, 3))
        self._right = np.zeros(3)

    def add(self, reference, measured) -> None:
        reference = np.asarray(reference, dtype=float) / self._scale
        measured = np.asarray(measured, dtype=float) / self._scale
        if self._last is not None:
            rate = (reference - self._last) / self.period_s
            basis = np.stack([np.ones_like(reference), reference, rate])          # 3 × channels
            self._normal = self._keep * self._normal + basis @ basis.T
            self._right = self._keep * self._right + basis @ (reference - measured)
        self._last = reference

    @property
    def delay_s(self) -> float | None:
        """The lag, s (None before any motion)."""
        if self._normal[2, 2] <= 1e-9:
            return None
        try:
            fit = np.linalg.solve(self._normal, self._right)
        except np.linalg.LinAlgError:
            return None
        return float(fit[2]) if np.isfinite(fit[2]) else None


class ContinuousLoadLoop:
    """The load-controlled DOFs of a continuous test (see the module docstring).

    Parameters
    ----------
    stiffness : array_like, shape (6, 6), or None
        The first K̃ at the control point (Broyden-updated at every sample); None only
        with no load axes.
    load_axes, displacement_axes : list of int
    command : array_like, shape (6,)
        Where the load axes' command starts (the box's pose).
    period_s : float
        The tick.
    settings : ContinuousSettings
    mixed : MixedModeSettings
        ``noise_floor`` and ``stiffness_bounds`` (Broyden), ``max_step_displacement``
        (the load axes' travel within one interval).
    """

    def __init__(self, stiffness, load_axes: list[int], displacement_axes: list[int], command, period_s: float,
                 settings: ContinuousSettings, mixed: MixedModeSettings):
        if stiffness is None and not load_axes:
            stiffness = np.eye(6)                   # nothing held in load: K̃ is never used
        k = np.array(stiffness, dtype=float)
        if k.shape != (6, 6) or not np.all(np.isfinite(k)) or np.any(np.diag(k) <= 0):
            raise ValueError("the initial stiffness Jacobian must be a finite 6x6 matrix with a positive diagonal")
        self.stiffness = k
        self._initial_diagonal = np.diag(k).copy()
        self.load_axes, self.displacement_axes = list(load_axes), list(displacement_axes)
        self.command = np.array(command, dtype=float)[self.load_axes]
        self.gain = settings.load_rate_per_s * period_s
        self.feedforward = settings.load_feedforward
        self.mixed = mixed
        self._interval_start = self.command.copy()
        self._last_u: np.ndarray | None = None
        self._last_f: np.ndarray | None = None
        self.updates = 0

    def update(self, load_targets: np.ndarray, loads: np.ndarray, displacement_increment: np.ndarray) -> np.ndarray:
        """This tick's command of the load axes: K̃_LL⁻¹·(g·(f̃ᵗ − f̃ᵐ) [− K̃_LD·Δũ_D]) added.

        Raises
        ------
        SpecimenYielding
            A load axis moved further than ``max_step_displacement`` since the last sample.
        """
        if not self.load_axes:
            return self.command
        k, lo, di = self.stiffness, self.load_axes, self.displacement_axes
        demand = self.gain * (load_targets - loads[lo])
        if di and self.feedforward:
            demand = demand - k[np.ix_(lo, di)] @ displacement_increment
        try:
            step = np.linalg.solve(k[np.ix_(lo, lo)], demand)
        except np.linalg.LinAlgError:
            step = demand / np.diag(k)[lo]
        self.command = self.command + step
        travel = np.abs(self.command - self._interval_start)
        cap = np.array(self.mixed.max_step_displacement)[lo]
        if np.any(travel > cap):
            j = int(np.argmax(travel / cap))
            raise SpecimenYielding(
                f"the load on {DOF_NAMES[lo[j]]} is not held: its command moved {travel[j] * 1e3:.3g} mm "
                f"within one interval (at most {cap[j] * 1e3:.3g} mm, max_step_displacement); the box holds")
        return self.command

    def sampled(self, measured: np.ndarray, loads: np.ndarray) -> None:
        """A target was reached: Broyden over the increments since the last sample (Eq. 5.9);
        the next interval's travel counts from here."""
        if self._last_u is not None:
            du = measured - self._last_u
            floor = np.array(self.mixed.noise_floor)[self.load_axes]
            # Only a load axis's own motion says anything about K̃_LL, the loop's gain: between
            # samples it moves microns, and a rank-one update driven by the lateral motion alone
            # (P-Δ, noise) took the RC pier's K_zz to a fifth of its elastic value, five times
            # the loop's gain, and the axial load into oscillation.
            if np.any(np.abs(du[self.load_axes]) >= floor):
                updated = broyden_update(self.stiffness, du, loads - self._last_f, self.mixed,
                                         self._initial_diagonal)
                if updated is not None:
                    self.stiffness = updated
                    self.updates += 1
            self._last_u, self._last_f = measured.copy(), loads.copy()
        else:
            self._last_u, self._last_f = measured.copy(), loads.copy()
        self._interval_start = self.command.copy()


@dataclass(frozen=True)
class Sample:
    """The box at the instant the path reached a target.

    Attributes
    ----------
    index : int
        The target's number, 1 = the first posted.
    time_s : float
        That instant on the runner's clock (test time, s).
    target : ndarray, shape (6,)
        The target: displacements on the displacement DOFs, loads on the load DOFs.
    measured, loads : ndarray, shape (6,)
        The measured pose and loads at that instant (interpolated between ticks).
    late_ticks : int
        Ticks the path ran slowed waiting for this target.
    strokes, forces : ndarray, shape (6,)
        The LVDTs and load cells at that instant (interpolated as the pose).
    command : ndarray, shape (6,)
        The pose commanded at the tick the target was reached in.
    """

    index: int
    time_s: float
    target: np.ndarray
    measured: np.ndarray
    loads: np.ndarray
    late_ticks: int = 0
    strokes: np.ndarray | None = None
    forces: np.ndarray | None = None
    command: np.ndarray | None = None

    @property
    def tracking_error(self) -> np.ndarray:
        """measured − target (m, rad on displacement DOFs; N, N·m on load DOFs)."""
        return self.measured - self.target


class ContinuousTest:
    """A continuous test on one box: the runner's :class:`Trajectory` (module docstring).

    Parameters
    ----------
    runner : StepRunner
        The box; the test starts from its present target pose.
    stiffness : array_like, shape (6, 6), or None
        The first K̃ at the control point (the mixed-mode controller's, say); None only
        with no DOF in load control.
    modes : sequence of 6 str
        ``"displacement"`` or ``"load"`` per DOF.
    ticks_per_step : float
        Ticks per target at full speed: the model's Δt × time scale / the tick.
    settings : ContinuousSettings
    mixed : MixedModeSettings, optional
        The load loop's Broyden and travel bounds.

    Attributes
    ----------
    samples : list of Sample
        Reached and not yet taken (:meth:`take_sample`).
    residual : DelayEstimator
        The measured pose's lag behind the path (≈ 0 when compensated).
    """

    def __init__(self, runner: StepRunner, stiffness, modes, ticks_per_step: float, settings: ContinuousSettings,
                 mixed: MixedModeSettings | None = None):
        chosen = parse_modes(modes)
        self.modes = chosen
        self.runner, self.settings = runner, settings
        self.mixed = mixed or MixedModeSettings()
        self.load_axes = [i for i, m in enumerate(chosen) if m is ControlMode.LOAD]
        self.displacement_axes = [i for i, m in enumerate(chosen) if m is ControlMode.DISPLACEMENT]
        # The load axes start where the box is (a ramp-hold step leaves them anywhere within its
        # stroke tolerance of its target, and the integrator would pull them there: a micron of
        # the RC pier's axial stiffness is 22 N); the runner's transfer to the path is bumpless.
        start = np.array(runner.target_pose, dtype=float)
        start[self.load_axes] = np.array(runner.measured[2], dtype=float)[self.load_axes]
        self._pose = start.copy()
        self.path = PredictorCorrector(start[self.displacement_axes], ticks_per_step, settings)
        self.load_loop = ContinuousLoadLoop(stiffness, self.load_axes, self.displacement_axes, start,
                                            runner.daq.period_s, settings, self.mixed)
        self.load_targets = np.array(runner.measured[3], dtype=float)[self.load_axes]
        scale = [1e-3 if axis < 3 else 1e-2 for axis in self.displacement_axes]
        self.residual = DelayEstimator(runner.daq.period_s, settings.delay_window_s, scale)
        self.servo = DelayEstimator(runner.daq.period_s, settings.delay_window_s, [1e-3] * 6)
        #: The τ the command leads the path by, s: the fixed one, or adapted as the test runs.
        self.compensated_delay_s = (settings.delay_s or 0.0) if settings.delay_compensation else 0.0
        self.samples: list[Sample] = []
        self.posted = 0
        self.reached = 0
        self.done = False
        self._queue: deque = deque()
        self._following = False
        self._finishing = False
        self._target: np.ndarray | None = None
        self._previous: tuple | None = None            # the last tick's time, pose and loads
        self._command = start[self.displacement_axes]
        self._late_at_post = 0
        self.reference = start.tolist()
        self.integrator_gain_per_s = settings.integrator_gain_per_s
        self.integrator_limit_m = settings.integrator_limit_m

    # ---- the coordinator's side --------------------------------------------------------
    def post_target(self, target) -> None:
        """The next target (6 values by the modes: m, rad or N, N·m), checked first.

        Raises
        ------
        LimitViolation
            The target's pose or its increment from the last one is out of the limits.
        ValueError
            Not six finite numbers, a target already waiting, or the test has finished.
        """
        if self._finishing or self.done:
            raise ValueError("the continuous test has finished: no more targets")
        target = as_pose(target, "target")
        pose = self._pose_of(target)
        last = self._pose_of(self._target) if self._target is not None else np.array(self.runner.target_pose)
        runner = self.runner
        runner.limits.check_target(pose, runner.kinematics.inverse(pose), last, runner.kinematics.inverse(last),
                                   runner.time_s)
        self.path.post(target[self.displacement_axes])
        self._target = target
        self.load_targets = target[self.load_axes]
        self.posted += 1
        self._late_at_post = self.path.late_ticks

    def follow(self, targets, interval_s: float, speed_margin: float) -> None:
        """A path known whole (a playlist): every target checked first, then each posted as the
        one before is reached, the test ending at the last.

        Each target and its increment from the one before are checked against the limits, and
        the speed the path asks of each actuator, about 1.5·|Δl| / ``interval_s`` (the
        quadratic through three targets), against ``speed_margin`` of its rated speed.

        Raises
        ------
        LimitViolation, ValueError
            A target out of the limits or too fast, naming its row; nothing moves.
        """
        runner = self.runner
        targets = [as_pose(t, f"row {k + 1}") for k, t in enumerate(targets)]
        if not targets:
            raise ValueError("a path needs at least one target")
        rated = speed_margin * np.array(runner.limits.rated_speed_m_s)
        last = np.array(runner.target_pose)
        last_strokes = runner.kinematics.inverse(last)
        for row, target in enumerate(targets, 1):
            pose = self._pose_of(target)
            strokes = runner.kinematics.inverse(pose)
            runner.limits.check_target(pose, strokes, last, last_strokes, runner.time_s)
            speed = PATH_SPEED_FACTOR * np.abs(strokes - last_strokes) / interval_s
            if np.any(speed > rated):
                j = int(np.argmax(speed / rated))
                shortest = float(np.max(PATH_SPEED_FACTOR * np.abs(strokes - last_strokes) / rated))
                raise ValueError(f"row {row} is too fast for actuator {j + 1}: about {speed[j] * 1e3:.3g} mm/s "
                                 f"over {interval_s:g} s, {rated[j] * 1e3:.3g} mm/s allowed; the shortest "
                                 f"interval it can take is {shortest:.3g} s")
            last, last_strokes = pose, strokes
        self._following = True
        self._queue.extend(targets[1:])
        self.post_target(targets[0])

    def finish(self) -> None:
        """No more targets: once the posted one is reached the test ends, holding there."""
        self._finishing = True
        if not self.path.known:
            self.done = True

    def take_sample(self) -> Sample | None:
        """The oldest sample not yet taken, or None."""
        return self.samples.pop(0) if self.samples else None

    @property
    def delay_s(self) -> float | None:
        """The box's delay, s: its strokes' lag behind their commands, the tick that carries a
        command included (None before the box moved)."""
        servo = self.servo.delay_s
        return None if servo is None else servo + self.runner.daq.period_s

    @property
    def residual_delay_s(self) -> float | None:
        """The measured pose's lag behind the path, s (≈ 0 when compensated; None before motion)."""
        return self.residual.delay_s

    def _adapt(self) -> None:
        """The adaptive τ: the box's delay as measured now (:attr:`delay_s`), within 0-``MAX_DELAY_S``."""
        s = self.settings
        measured, residual = self.delay_s, self.residual.delay_s
        if s.delay_compensation and s.delay_s is None and measured is not None:
            self.compensated_delay_s = min(max(measured + (residual or 0.0), 0.0), MAX_DELAY_S)

    # ---- the runner's side ---------------------------------------------------------------
    def pose(self, time_s: float, measured: tuple) -> list[float]:
        """This tick's pose: the path (compensated) on the displacement DOFs, the load loop's
        command on the load DOFs; a sample when the path reached its target since the last tick."""
        pose_now = np.array(measured[2], dtype=float)
        loads_now = np.array(measured[3], dtype=float)
        actuators_now = (np.array(measured[0], dtype=float), np.array(measured[1], dtype=float))
        # the command written last tick against the strokes it produced: the servo's lag less a tick
        self.servo.add(self.runner.command, measured[0])
        reached = self.path.advance()
        if reached is not None:
            self._sample(reached, time_s, pose_now, loads_now, actuators_now)
        elif not self.path.known and self.path.waited_ticks * self.runner.daq.period_s > self.settings.max_wait_s:
            raise TrajectoryFault(f"no next target {self.settings.max_wait_s:g} s after the last one was due "
                                  "(the coordinator is late or gone); the box holds")
        here = self.path.value(self.path.phase)
        self.residual.add(here, pose_now[self.displacement_axes])
        self._adapt()
        lead = self.compensated_delay_s
        if self.done:
            command = self.path.last_target                 # the test ends holding at its last target
        else:
            command = here + lead * self.path.rate(self.runner.daq.period_s) if lead > 0 else here
        increment = command - self._command
        self._command = command
        pose = self._pose.copy()
        pose[self.displacement_axes] = command
        pose[self.load_axes] = self.load_loop.update(self.load_targets, loads_now, increment)
        self._pose = pose
        reference = pose.copy()
        reference[self.displacement_axes] = self.path.last_target if self.done else here
        self.reference = reference.tolist()
        self._previous = (time_s, pose_now, loads_now, actuators_now)
        return pose.tolist()

    def _sample(self, over: float, time_s: float, pose_now: np.ndarray, loads_now: np.ndarray,
                actuators_now: tuple) -> None:
        """The target was reached ``over`` ticks before this one: interpolate the readings. A
        path being followed (:meth:`follow`) heads for its next target at once."""
        strokes_now, forces_now = actuators_now
        if self._previous is None:
            measured, loads, strokes, forces, instant = pose_now, loads_now, strokes_now, forces_now, time_s
        else:
            t0, pose0, loads0, (strokes0, forces0) = self._previous
            w = 1.0 - over                           # the weight of this tick's readings
            measured, loads = pose0 + w * (pose_now - pose0), loads0 + w * (loads_now - loads0)
            strokes, forces = strokes0 + w * (strokes_now - strokes0), forces0 + w * (forces_now - forces0)
            instant = t0 + w * (time_s - t0)
        self.load_loop.sampled(measured, loads)
        self.reached += 1
        self.samples.append(Sample(index=self.reached, time_s=instant,
                                   target=self._target.copy(), measured=measured, loads=loads,
                                   late_ticks=self.path.late_ticks - self._late_at_post,
                                   strokes=strokes, forces=forces, command=self._pose.copy()))
        if self._queue:
            self.post_target(self._queue.popleft())
        elif self._following:
            self.finish()
        if self._finishing and not self.path.known:
            self.done = True

    def _pose_of(self, target: np.ndarray) -> np.ndarray:
        """The pose a target asks for: its displacements, the present command on the load DOFs."""
        pose = self._pose.copy()
        pose[self.displacement_axes] = target[self.displacement_axes]
        return pose
