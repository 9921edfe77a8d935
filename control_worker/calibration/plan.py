"""The six-length calibration (report §4.3.4 steps 4-7) as a worker plan.

The same procedure as :func:`procedure.calibrate` (written once, as requests,
in :mod:`procedure`; ``calibrate`` drives it blocking): here the worker's loop advances it (:mod:`control_worker.worker.plans`): every move is a
``("stroke-step", strokes, settings)`` request through the normal step
machinery (limits, holds on a trip, cancel), and every stop a
``("read", samples)`` request, answered with the ``(poses, strokes)`` arrays
of ``samples`` ticks of external readings (NaN without a simulated
instrument: :func:`stroke_stops` then keeps only the strokes) and LVDT
strokes while the command holds. The geometry being calibrated is kept in the plan: the runner's
kinematics do not change until an admin accepts the result.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from control_worker.calibration.procedure import CalibrationSettings, iterate, stops
from control_worker.calibration.sensitivity import compute_sensitivity
from control_worker.control.step_runner import StepRunner

Plan = Generator[tuple, object, dict]


def check_paths(runner: StepRunner, paths: np.ndarray) -> None:
    """Refuse, before any motion, paths whose strokes or poses are beyond the limits."""
    limits = runner.limits
    limits.check_path([runner.target_pose] * len(paths), paths, runner.time_s)     # strokes first
    poses = [runner.kinematics.forward(path, guess=np.zeros(6)) for path in paths]
    limits.check_path(poses, paths, runner.time_s)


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
    zeros, at_paths = yield from stops(runner, first.paths_m, settings)
    table = []
    for k, zero in enumerate(zeros):
        table.append({"stop": 2 * k, "path": None, "strokes_m": zero.strokes.tolist(),
                      "stroke_error_m": zero.stroke_error.tolist()})
        if k < len(at_paths):
            table.append({"stop": 2 * k + 1, "path": k, "strokes_m": at_paths[k].strokes.tolist(),
                          "stroke_error_m": at_paths[k].stroke_error.tolist()})
    return {"state": "awaiting-import", "method": "lengths",
            "initial_lengths_before_m": runner.kinematics.geometry.initial_lengths_m.tolist(),
            "paths_m": first.paths_m.tolist(), "stops": table}


def _iterate(runner: StepRunner, settings: CalibrationSettings, nominal, first) -> Plan:
    geometry, history = yield from iterate(runner, settings, nominal, first.paths_m)
    return {"state": "pending", "method": "lengths",
            "initial_lengths_before_m": nominal.initial_lengths_m.tolist(),
            "initial_lengths_after_m": geometry.initial_lengths_m.tolist(),
            "paths_m": first.paths_m.tolist(), "sensitivity": first.matrices.tolist(),
            "rank": first.rank, "condition_number": first.condition_number,
            "cartesian_errors_before": history[0].cartesian_errors.tolist(),
            "cartesian_errors_after": history[-1].cartesian_errors.tolist(),
            "error_norm_before": history[0].error_norm, "error_norm_after": history[-1].error_norm,
            "iteration_history": [it.to_dict() for it in history]}
