"""An external instrument's readings imported as CSV, completing a calibration.

The worker's ``calibrate`` plan with ``instrument: "import"`` drives the paths
and records the LVDT strokes at every stop (:func:`plan.stroke_stops`); the
instrument's own readings of the same stops arrive afterwards as CSV::

    stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad
    0,0.0000012,-0.0000003,...

one row per reading, in box axes at the control point, at least two rows per
stop (their mean and standard error are the stop's reading). Every stop of
the table must be present, and no other. The update is then one pass of
Eqs. 4.25-4.28 and 4.19; as no measurement follows it, the "after" table is
the residual the update predicts, εU − SU·εl.

The full method's stops (:func:`plan.full_stroke_stops`, numbered 0..n−1, with
the time each was read) are completed the same way by :func:`full_import`:
the identification of :mod:`full` on the imported poses.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from control_worker.calibration.full import FullCalibrationSettings, KinematicModel
from control_worker.calibration.plan import calibration_section, full_result, identify_readings, length_table
from control_worker.calibration.procedure import Reading, errors_from_readings
from control_worker.calibration.sensitivity import CalibrationError, compute_sensitivity, solve_length_errors
from control_worker.geometry import Geometry

HEADER = ("stop", "x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad")
MAX_ROWS = 20_000


def parse_readings(text: str, stop_count: int) -> dict[int, np.ndarray]:
    """The CSV's rows grouped by stop: ``{stop: array (rows, 6)}``; raises :class:`CalibrationError`."""
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or tuple(cell.strip() for cell in rows[0]) != HEADER:
        raise CalibrationError(f"the first line of the CSV must be {','.join(HEADER)}")
    if len(rows) - 1 > MAX_ROWS:
        raise CalibrationError(f"at most {MAX_ROWS} readings, got {len(rows) - 1}")
    grouped: dict[int, list[list[float]]] = {}
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(HEADER):
            raise CalibrationError(f"line {line}: {len(HEADER)} columns expected, got {len(row)}")
        try:
            stop, values = int(row[0]), [float(cell) for cell in row[1:]]
        except ValueError:
            raise CalibrationError(f"line {line}: a stop number and six numbers expected") from None
        if not 0 <= stop < stop_count:
            raise CalibrationError(f"line {line}: stop {stop} is not one of the calibration's 0-{stop_count - 1}")
        if not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"line {line}: readings must be finite")
        grouped.setdefault(stop, []).append(values)
    thin = [stop for stop in range(stop_count) if len(grouped.get(stop, [])) < 2]
    if thin:
        raise CalibrationError(f"stop(s) {', '.join(map(str, thin))} need at least two readings each")
    return {stop: np.array(values) for stop, values in grouped.items()}


def apply_import(record: dict, text: str, geometry: Geometry, control_point_m,
                 measurement_sigma=None) -> dict:
    """The pending result of an ``awaiting-import`` ``record`` and the instrument's CSV ``text``.

    ``geometry`` is the one the strokes were taken with. Raises
    :class:`CalibrationError` for a bad CSV; ``record`` is not changed.
    """
    table = record["stops"]
    readings = parse_readings(text, len(table))
    joined = []
    for entry in table:
        poses = readings[entry["stop"]]
        joined.append(Reading(poses.mean(axis=0), poses.std(axis=0, ddof=1) / math.sqrt(len(poses)),
                              np.array(entry["strokes_m"]), np.array(entry["stroke_error_m"])))
    zeros = [r for r, entry in zip(joined, table) if entry["path"] is None]
    stops = [r for r, entry in zip(joined, table) if entry["path"] is not None]
    sensitivity = compute_sensitivity(geometry, record["paths_m"], control_point_m)
    errors, noise = errors_from_readings(geometry, control_point_m, zeros, stops)
    increment = solve_length_errors(sensitivity.extended, errors, measurement_sigma)
    residual = errors - (sensitivity.extended @ increment).reshape(errors.shape)
    after = geometry.with_initial_lengths(geometry.initial_lengths_m + increment)     # Eq. (4.19)
    return {"state": "pending", "method": record["method"], "instrument": "import",
            "initial_lengths_before_m": record["initial_lengths_before_m"],
            "initial_lengths_after_m": after.initial_lengths_m.tolist(),
            "calibration_after": calibration_section(after, np.zeros(6), record.get("calibration_before"), pins=False),
            "table_4_6_initial_lengths": length_table(geometry.initial_lengths_m, after.initial_lengths_m),
            "paths_m": record["paths_m"], "sensitivity": sensitivity.matrices.tolist(),
            "rank": sensitivity.rank, "condition_number": sensitivity.condition_number,
            "cartesian_errors_before": errors.tolist(), "cartesian_errors_after": residual.tolist(),
            "after_is_prediction": True,
            "error_norm_before": float(np.linalg.norm(errors)), "error_norm_after": float(np.linalg.norm(residual)),
            "noise_norm": float(np.linalg.norm(noise)), "stops": table}


def full_import(record: dict, text: str, geometry: Geometry, control_point_m, truth=None):
    """The identification of an ``awaiting-import`` full-method ``record`` from the CSV ``text``.

    The CSV is checked now (:class:`CalibrationError`, ``record`` unchanged);
    the returned function (no arguments) identifies θ
    (:func:`plan.identify_readings`) and returns the pending result, whose
    verification is missing: it needs the instrument live, so calibrate again
    with it or verify after accepting. ``geometry``: the one the strokes were
    taken with; ``truth``: the simulation's θ or None.
    """
    table = record["stops"]
    readings = parse_readings(text, len(table))
    joined = [Reading(readings[e["stop"]].mean(axis=0),
                      readings[e["stop"]].std(axis=0, ddof=1) / math.sqrt(len(readings[e["stop"]])),
                      np.array(e["strokes_m"]), np.array(e["stroke_error_m"])) for e in table]
    settings = FullCalibrationSettings.model_validate(record["settings"])
    model = KinematicModel(geometry, np.asarray(control_point_m, dtype=float))
    poses = np.array([e["pose"] for e in table])

    def identified() -> dict:
        identification = identify_readings(model, joined, settings)
        out, _ = full_result(model, poses, identification, np.array(record["gains_before"]),
                             record.get("calibration_before"), truth)
        return {**out, "instrument": "import", "verification": None, "stops": table,
                "stops_journaled": record.get("stops_journaled")}

    return identified
