"""Run the calibration on a box: stroke paths, external measurement, iterations (report §4.4.2).

Each iteration (report §4.3.4 steps 4-7) imposes every stroke path δl^(k) in
actuator space, returning to zero stroke in between, and averages the
external pose measurement over ``samples`` readings (one per controller tick)
at every stop. u^m is the measured displacement from the zero-stroke
position (the mean of that iteration's zero-stroke readings), u^c is Eq.
(4.16) at the LVDT strokes averaged over the same readings, εU = u^m − u^c
(Eqs. 4.15, 4.25), εl = SU⁺·εU (Eq. 4.28) and l̄ ← l̄ + εl (Eq. 4.19): with
u^m ≈ u^c + SU·(l_true − l̄) this sign moves l̄ onto the true lengths.

Moves are split into ramp-hold steps small enough for the runner's
increment limits; only the last step of a move holds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from control_worker.calibration.sensitivity import (MAX_CONDITION, CalibrationError, Sensitivity,
                                                    calculated_displacement, compute_sensitivity,
                                                    solve_length_errors)
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult, StepRunner
from control_worker.geometry import Geometry
from control_worker.kinematics import Kinematics

Six = tuple[float, float, float, float, float, float]
INCREMENT_MARGIN = 0.8   # sub-steps use at most this share of the increment limits


class CalibrationSettings(BaseModel):
    """Paths, step timing, averaging and stopping rules of the calibration."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    paths_m: tuple[Six, ...] | None = Field(None, description="δl^(k), m; None: Table 4.1 for this box")
    step: RampHoldSettings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.3)
    samples: int = Field(1000, ge=2, description="external readings averaged per stop")
    max_iterations: int = Field(5, ge=1)
    tolerance_m: float = Field(2e-6, gt=0, description="stop once every |εl| is below this")
    noise_factor: float = Field(2.0, ge=0, description="stop once |εU| ≤ this × its noise")
    max_condition: float = Field(MAX_CONDITION, gt=1)
    measurement_sigma: Six | None = Field(
        None, description="σ of one external reading per DOF (m, rad): weights of Eq. 4.24")


@dataclass(frozen=True)
class Reading:
    """Means over one stop, shape (6,) each: external pose (m, rad), LVDT strokes (m),
    and the standard errors of both means."""

    pose: np.ndarray
    pose_error: np.ndarray
    strokes: np.ndarray
    stroke_error: np.ndarray


def reading(poses, strokes) -> Reading:
    """Means and standard errors of one stop's readings, arrays of shape (samples, 6)."""
    poses, strokes = np.asarray(poses, dtype=float), np.asarray(strokes, dtype=float)
    root = math.sqrt(len(poses))
    return Reading(poses.mean(axis=0), poses.std(axis=0, ddof=1) / root,
                   strokes.mean(axis=0), strokes.std(axis=0, ddof=1) / root)


def _read(runner: StepRunner, measure: Callable[[], np.ndarray], samples: int) -> tuple[np.ndarray, np.ndarray]:
    """Hold the present command for ``samples`` ticks: the external readings and LVDT strokes."""
    poses, strokes = [], []
    for _ in range(samples):
        runner.hold(1)
        poses.append(np.asarray(measure(), dtype=float))
        strokes.append(runner.daq.read_strokes())
    poses, strokes = np.array(poses), np.array(strokes)
    if poses.shape != (samples, 6) or not np.all(np.isfinite(poses)):
        raise CalibrationError("the external measurement must return six finite numbers (m, rad)")
    return poses, strokes


def read_point(runner: StepRunner, measure: Callable[[], np.ndarray], samples: int) -> Reading:
    """Hold the present command and average ``samples`` external readings, one per tick."""
    return reading(*_read(runner, measure, samples))


def drive(runner: StepRunner, measure: Callable[[], np.ndarray] | None, requests: Generator,
          on_progress: Callable[[int, int, str], None] | None = None):
    """Run a procedure written as requests (as the worker's loop does) on ``runner``'s
    DAQ clock, blocking: ``("step" | "stroke-step", target, settings)`` get the
    step's result, ``("read", samples)`` the ``(poses, strokes)`` of :func:`_read`;
    ``("progress", k, n, unit)`` (what a worker's status shows) goes to
    ``on_progress(k, n, unit)``, if given. Returns what the procedure returns."""
    answer = None
    try:
        while True:
            request = requests.send(answer)
            kind = request[0]
            if kind == "read":
                answer = _read(runner, measure, request[1])
            elif kind == "progress":
                if on_progress is not None:
                    on_progress(*request[1:])
                answer = None
            else:
                answer = (runner.run_step if kind == "step" else runner.run_stroke_step)(request[1], request[2])
    except StopIteration as done:
        return done.value


def _stroke_path_count(kin: Kinematics, start, target, start_pose, count: int, increment) -> int:
    """Sub-steps for a move linear in strokes whose poses, not linear in them, keep every
    sub-step's Cartesian increment within ``INCREMENT_MARGIN`` of ``increment``."""
    while True:
        poses, guess = [start_pose], start_pose
        for k in range(1, count + 1):
            guess = kin.forward(start + (target - start) * (k / count), guess=guess)
            poses.append(guess)
        worst = np.max(np.abs(np.diff(poses, axis=0)) / (INCREMENT_MARGIN * np.asarray(increment)))
        if worst <= 1.0:
            return count
        count = math.ceil(count * worst)


def move_requests(runner: StepRunner, target, settings: RampHoldSettings, cartesian: bool) -> Generator:
    """Ramp-hold to ``target`` strokes (m) or, with ``cartesian``, a pose (m, rad), as
    requests; returns the last step's result.

    The move is cut into equal steps, linear in its own space, each within
    ``INCREMENT_MARGIN`` of the runner's stroke and Cartesian increment limits
    (for a stroke move, checked at the poses of its sub-steps);
    the intermediate steps do not hold.
    """
    kin, limits = runner.kinematics, runner.limits
    target = np.asarray(target, dtype=float)
    if cartesian:
        start = runner.target_pose.copy()
        d_pose, d_strokes = target - start, kin.inverse(target) - runner.target_strokes
    else:
        start = runner.target_strokes.copy()
        d_pose, d_strokes = kin.forward(target, guess=runner.target_pose) - runner.target_pose, target - start
    ratio = max(np.max(np.abs(d_strokes) / limits.increment_stroke),
                np.max(np.abs(d_pose) / limits.increment_cartesian)) / INCREMENT_MARGIN
    count = max(1, math.ceil(ratio))
    if not cartesian:
        count = _stroke_path_count(kin, start, target, runner.target_pose, count, limits.increment_cartesian)
    passing = settings.model_copy(update={"hold_time_s": 0.0})
    kind = "step" if cartesian else "stroke-step"
    for k in range(1, count):
        yield (kind, start + (target - start) * (k / count), passing)
    return (yield (kind, target, settings))


def move(runner: StepRunner, target, settings: RampHoldSettings, cartesian: bool) -> StepResult:
    """:func:`move_requests`, blocking; the last step's result."""
    return drive(runner, None, move_requests(runner, target, settings, cartesian))


@dataclass(frozen=True)
class CalibrationIteration:
    """One pass over the paths: εu per path, its norm and noise, the εl found."""

    iteration: int
    cartesian_errors: np.ndarray      # (n, 6) εu|δl^(k), m and rad
    error_norm: float                 # |εU|, SI
    noise_norm: float                 # |εU| expected from the readings' scatter alone
    increment_m: np.ndarray           # εl (Eq. 4.28)
    applied: bool                     # False: |εU| did not improve, l̄ kept

    def to_dict(self) -> dict:
        return {"iteration": self.iteration, "cartesian_errors": self.cartesian_errors.tolist(),
                "error_norm": self.error_norm, "noise_norm": self.noise_norm,
                "increment_m": self.increment_m.tolist(), "applied": self.applied}


@dataclass(frozen=True)
class CalibrationResult:
    """Calibrated geometry, the iterations, and SU at the starting (nominal) lengths."""

    nominal: Geometry
    calibrated: Geometry
    sensitivity: Sensitivity
    history: list[CalibrationIteration]

    @property
    def recovered_errors_m(self) -> np.ndarray:
        """Total correction, calibrated l0 − nominal l0, m."""
        return self.calibrated.initial_lengths_m - self.nominal.initial_lengths_m

    def to_dict(self) -> dict:
        s = self.sensitivity
        return {"recovered_errors": self.recovered_errors_m.tolist(),
                "calibrated_initial_lengths_m": self.calibrated.initial_lengths_m.tolist(),
                "nominal_initial_lengths_m": self.nominal.initial_lengths_m.tolist(),
                "iterations": len(self.history),
                "iteration_history": [it.to_dict() for it in self.history],
                "paths_m": s.paths_m.tolist(), "sensitivity": s.matrices.tolist(),
                "calculated_displacements": s.displacements.tolist(),
                "rank": s.rank, "condition_number": s.condition_number}


def _pose_error(kin: Kinematics, reading: Reading) -> np.ndarray:
    """Standard error of Ω at the averaged strokes, from theirs through J_k⁻¹ (linearised)."""
    inverse = np.linalg.inv(kin.jacobian(kin.forward(reading.strokes, guess=np.zeros(6))))
    return np.sqrt(inverse ** 2 @ reading.stroke_error ** 2)


def stops(runner: StepRunner, paths: np.ndarray, settings: CalibrationSettings, counter=None,
          phase: str = "identification") -> Generator:
    """Steps 4-5 of report §4.3.4 as requests: zero, then each path and back; returns
    the :class:`Reading` at zero stroke (n + 1) and at every path (n).

    With ``counter`` (a :class:`stop_records.StopCounter`) every stop is also
    a ``("record", stop)`` request, for the worker's step journal. Before each stop a
    ``("progress", k, 2n + 1, "stop")`` says which stop of this pass comes next.
    """
    def stop(target) -> Generator:
        result = yield from move_requests(runner, target, settings.step, cartesian=False)
        taken = reading(*(yield ("read", settings.samples)))
        if counter is not None:
            yield counter.record(result, taken, phase)
        return taken

    zero = np.zeros(6)
    count = 2 * len(paths) + 1
    yield ("progress", 1, count, "stop")
    zeros, at_paths = [(yield from stop(zero))], []
    for k, path in enumerate(paths):
        yield ("progress", 2 * k + 2, count, "stop")
        at_paths.append((yield from stop(path)))
        yield ("progress", 2 * k + 3, count, "stop")
        zeros.append((yield from stop(zero)))
    return zeros, at_paths


def errors_from_readings(geometry: Geometry, point, zeros: list[Reading],
                         at_paths: list[Reading]) -> tuple[np.ndarray, np.ndarray]:
    """εu (n, 6) at ``geometry`` and its standard error (n, 6).

    The standard error combines the scatter of the external readings and of
    the LVDT strokes u^c is calculated from, at the stop and at zero stroke.
    """
    kin = Kinematics(geometry, point)
    zero_pose = np.mean([z.pose for z in zeros], axis=0)
    zero_strokes = np.mean([z.strokes for z in zeros], axis=0)
    zero_var = np.sum([z.pose_error ** 2 + _pose_error(kin, z) ** 2 for z in zeros], axis=0) / len(zeros) ** 2
    errors = np.array([s.pose - zero_pose - calculated_displacement(geometry, s.strokes, point, zero_strokes)
                       for s in at_paths])
    noise = np.sqrt([s.pose_error ** 2 + _pose_error(kin, s) ** 2 + zero_var for s in at_paths])
    return errors, noise


def iterate(runner: StepRunner, settings: CalibrationSettings, nominal: Geometry,
            paths: np.ndarray, counter=None) -> Generator:
    """Iterations of steps 4-7 of report §4.3.4 as requests; returns the calibrated
    geometry and the :class:`CalibrationIteration` history.

    Stops after ``max_iterations``, or once |εU| no longer decreases (that
    iteration's εl is not applied), every |εl| ≤ ``tolerance_m``, or |εU| is
    within ``noise_factor`` of its noise. The geometry being calibrated stays
    here: the runner's kinematics are not changed. ``counter``: see :func:`stops`.
    """
    point = runner.kinematics.control_point_m
    geometry, history, previous = nominal, [], math.inf
    for iteration in range(1, settings.max_iterations + 1):
        sensitivity = compute_sensitivity(geometry, paths, point, settings.max_condition)
        zeros, at_paths = yield from stops(runner, paths, settings, counter, f"iteration {iteration}")
        errors, noise = errors_from_readings(geometry, point, zeros, at_paths)
        norm, noise_norm = float(np.linalg.norm(errors)), float(np.linalg.norm(noise))
        increment = solve_length_errors(sensitivity.extended, errors, settings.measurement_sigma)
        applied = norm < previous
        history.append(CalibrationIteration(iteration, errors, norm, noise_norm, increment, applied))
        if not applied:
            break
        geometry = geometry.with_initial_lengths(geometry.initial_lengths_m + increment)   # Eq. (4.19)
        if np.max(np.abs(increment)) <= settings.tolerance_m or norm <= settings.noise_factor * noise_norm:
            break
        previous = norm
    return geometry, history


def calibrate(runner: StepRunner, measure: Callable[[], np.ndarray],
              settings: CalibrationSettings | None = None,
              on_progress: Callable[[int, int, str], None] | None = None) -> CalibrationResult:
    """Iterate steps 4-7 of report §4.3.4 on ``runner``'s box; adopt the calibrated geometry.

    Stops after ``max_iterations``, or once |εU| no longer decreases (that
    iteration's εl is not applied), every |εl| ≤ ``tolerance_m``, or |εU| is
    within ``noise_factor`` × the norm its readings' noise alone would give.
    Raises :class:`CalibrationError` before any motion when SU is rank
    deficient or ill-conditioned. Poses are in box axes at the runner's
    control point, as the external system measures them; the runner adopts
    the calibrated geometry (:meth:`StepRunner.set_kinematics`) and the box
    ends at zero stroke.

    ``on_progress(done, total, what)`` is told before every stop and once after
    the last: ``done`` stops of the ``total`` of the iterations begun so far (each
    iteration adds 2n + 1 stops as it begins; how many run is known only at the end).
    """
    settings = settings or CalibrationSettings()
    nominal, point = runner.kinematics.geometry, runner.kinematics.control_point_m
    first = compute_sensitivity(nominal, settings.paths_m, point, settings.max_condition)
    passes = 0

    def stop_next(k: int, count: int, unit: str) -> None:         # stop k of this iteration comes next
        nonlocal passes
        passes += k == 1
        on_progress((passes - 1) * count + k - 1, passes * count, f"iteration {passes}: {unit} {k} of {count}")

    geometry, history = drive(runner, measure, iterate(runner, settings, nominal, first.paths_m),
                              None if on_progress is None else stop_next)
    if on_progress is not None:
        done = len(history) * (2 * len(first.paths_m) + 1)
        on_progress(done, done, "done")
    runner.set_kinematics(Kinematics(geometry, point))
    return CalibrationResult(nominal, geometry, first, history)
