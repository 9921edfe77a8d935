"""The six-length calibration (report §4.3.4 steps 4-7) as a worker plan.

The same procedure as :func:`procedure.calibrate`, but as a generator the
worker's loop advances (:mod:`control_worker.worker.plans`): every move is a
``("stroke-step", strokes, settings)`` request through the normal step
machinery (limits, holds on a trip, cancel), and every stop a
``("read", samples)`` request, answered with the ``(poses, strokes)`` arrays
of ``samples`` ticks of external readings (NaN without a simulated
instrument: :func:`stroke_stops` then keeps only the strokes) and LVDT
strokes while the command holds. The geometry being calibrated is kept in the plan: the runner's
kinematics do not change until an admin accepts the result.
"""

from __future__ import annotations

import math
from collections.abc import Generator

import numpy as np

from control_worker.calibration.procedure import (INCREMENT_MARGIN, CalibrationIteration, CalibrationSettings,
                                                  Reading, _pose_error, _stroke_path_count)
from control_worker.calibration.sensitivity import calculated_displacement, compute_sensitivity, solve_length_errors
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.kinematics import Kinematics

Plan = Generator[tuple, object, dict]


def reading(poses, strokes) -> Reading:
    """Means and standard errors of one stop's readings, arrays of shape (samples, 6)."""
    poses, strokes = np.asarray(poses, dtype=float), np.asarray(strokes, dtype=float)
    root = math.sqrt(len(poses))
    return Reading(poses.mean(axis=0), poses.std(axis=0, ddof=1) / root,
                   strokes.mean(axis=0), strokes.std(axis=0, ddof=1) / root)


def check_paths(runner: StepRunner, paths: np.ndarray) -> None:
    """Refuse, before any motion, paths whose strokes or poses are beyond the limits."""
    limits = runner.limits
    limits.check_path([runner.target_pose] * len(paths), paths, runner.time_s)     # strokes first
    poses = [runner.kinematics.forward(path, guess=np.zeros(6)) for path in paths]
    limits.check_path(poses, paths, runner.time_s)


def _move(runner: StepRunner, target: np.ndarray, settings: RampHoldSettings) -> Plan:
    """A stroke move cut into sub-steps within the increment limits (as ``procedure.move``)."""
    kin, limits = runner.kinematics, runner.limits
    start, start_pose = runner.target_strokes.copy(), runner.target_pose.copy()
    d_pose = kin.forward(target, guess=start_pose) - start_pose
    ratio = max(np.max(np.abs(target - start) / limits.increment_stroke),
                np.max(np.abs(d_pose) / limits.increment_cartesian)) / INCREMENT_MARGIN
    count = _stroke_path_count(kin, start, target, start_pose, max(1, math.ceil(ratio)),
                               limits.increment_cartesian)
    passing = settings.model_copy(update={"hold_time_s": 0.0})
    for k in range(1, count):
        yield ("stroke-step", start + (target - start) * (k / count), passing)
    yield ("stroke-step", target, settings)


def _stops(runner: StepRunner, paths: np.ndarray, settings: CalibrationSettings) -> Generator[tuple, object, tuple]:
    """Steps 4-5 of report §4.3.4: zero, then each path and back; the readings at every stop."""
    zero = np.zeros(6)
    yield from _move(runner, zero, settings.step)
    zeros, stops = [reading(*(yield ("read", settings.samples)))], []
    for path in paths:
        yield from _move(runner, path, settings.step)
        stops.append(reading(*(yield ("read", settings.samples))))
        yield from _move(runner, zero, settings.step)
        zeros.append(reading(*(yield ("read", settings.samples))))
    return zeros, stops


def errors_from_readings(geometry, point, zeros: list[Reading], stops: list[Reading]) -> tuple[np.ndarray, np.ndarray]:
    """εu (n, 6) and its standard error, as ``procedure.measure_errors``, at ``geometry``."""
    kin = Kinematics(geometry, point)
    zero_pose = np.mean([z.pose for z in zeros], axis=0)
    zero_strokes = np.mean([z.strokes for z in zeros], axis=0)
    zero_var = np.sum([z.pose_error ** 2 + _pose_error(kin, z) ** 2 for z in zeros], axis=0) / len(zeros) ** 2
    errors = np.array([s.pose - zero_pose - calculated_displacement(geometry, s.strokes, point, zero_strokes)
                       for s in stops])
    noise = np.sqrt([s.pose_error ** 2 + _pose_error(kin, s) ** 2 + zero_var for s in stops])
    return errors, noise


def _checked(runner: StepRunner, settings: CalibrationSettings):
    """SU at the lengths in use (rank, condition) and the paths against the limits, before any motion."""
    first = compute_sensitivity(runner.kinematics.geometry, settings.paths_m, runner.kinematics.control_point_m,
                                settings.max_condition)
    check_paths(runner, first.paths_m)
    return first


def lengths_calibration(runner: StepRunner, settings: CalibrationSettings) -> Plan:
    """Iterate steps 4-7 of report §4.3.4 (Eqs. 4.15-4.28, l̄ ← l̄ + εl by Eq. 4.19) as requests.

    Stops by the rules of :func:`procedure.calibrate`. Raises
    :class:`CalibrationError` (rank, condition) or a :class:`LimitViolation`
    (paths beyond the limits) at once, before returning the plan. The plan
    returns the pending result: the starting and calibrated initial lengths
    (m), the εu table per path before (first iteration) and after (the last
    iteration, measured at the lengths the ones before it found), the
    sensitivity matrices (Table 4.2 layout) and the iteration history.
    """
    first = _checked(runner, settings)
    return _iterate(runner, settings, runner.kinematics.geometry, first)


def stroke_stops(runner: StepRunner, settings: CalibrationSettings) -> Plan:
    """One pass over the paths for an external instrument whose readings are imported later.

    Checks as :func:`lengths_calibration`. The plan returns the stop table
    (state "awaiting-import"): per stop its number, the path (None at zero
    stroke) and the LVDT strokes averaged there with their standard error;
    :func:`csv_import.apply_import` completes it with the instrument's CSV.
    """
    first = _checked(runner, settings)
    return _stroke_table(runner, settings, first)


def _stroke_table(runner: StepRunner, settings: CalibrationSettings, first) -> Plan:
    zeros, stops = yield from _stops(runner, first.paths_m, settings)
    table = []
    for k, zero in enumerate(zeros):
        table.append({"stop": 2 * k, "path": None, "strokes_m": zero.strokes.tolist(),
                      "stroke_error_m": zero.stroke_error.tolist()})
        if k < len(stops):
            table.append({"stop": 2 * k + 1, "path": k, "strokes_m": stops[k].strokes.tolist(),
                          "stroke_error_m": stops[k].stroke_error.tolist()})
    return {"state": "awaiting-import", "method": "lengths",
            "initial_lengths_before_m": runner.kinematics.geometry.initial_lengths_m.tolist(),
            "paths_m": first.paths_m.tolist(), "stops": table}


def _iterate(runner: StepRunner, settings: CalibrationSettings, nominal, first) -> Plan:
    point = runner.kinematics.control_point_m
    geometry, history, previous = nominal, [], math.inf
    for iteration in range(1, settings.max_iterations + 1):
        sensitivity = compute_sensitivity(geometry, first.paths_m, point, settings.max_condition)
        zeros, stops = yield from _stops(runner, first.paths_m, settings)
        errors, noise = errors_from_readings(geometry, point, zeros, stops)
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
    return {"state": "pending", "method": "lengths",
            "initial_lengths_before_m": nominal.initial_lengths_m.tolist(),
            "initial_lengths_after_m": geometry.initial_lengths_m.tolist(),
            "paths_m": first.paths_m.tolist(), "sensitivity": first.matrices.tolist(),
            "rank": first.rank, "condition_number": first.condition_number,
            "cartesian_errors_before": history[0].cartesian_errors.tolist(),
            "cartesian_errors_after": history[-1].cartesian_errors.tolist(),
            "error_norm_before": history[0].error_norm, "error_norm_after": history[-1].error_norm,
            "iteration_history": [it.to_dict() for it in history]}
