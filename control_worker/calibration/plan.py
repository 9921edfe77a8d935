"""The calibrations as worker plans: the six-length method (report §4.3.4 steps 4-7)
and the full kinematic calibration (:mod:`control_worker.calibration.full`).

The same procedure as :func:`procedure.calibrate` (written once, as requests,
in :mod:`procedure`; ``calibrate`` drives it blocking): here the worker's loop advances it (:mod:`control_worker.worker.plans`): every move is a
``("stroke-step", strokes, settings)`` request through the normal step
machinery (limits, holds on a trip, cancel), and every stop a
``("read", samples)`` request, answered with the ``(poses, strokes)`` arrays
of ``samples`` ticks of external readings (NaN without a simulated
instrument: :func:`stroke_stops` then keeps only the strokes) and LVDT
strokes while the command holds. The geometry being calibrated is kept in the plan: the runner's
kinematics do not change until an admin accepts the result.

Both plans verify (:mod:`verification_plan`) before identifying and again on
the updated model, and journal every stop (:mod:`stop_records`). The full
method's pose design and identification are ``("compute", function)``
requests: the worker runs them off the control loop and answers with their
value. The pending result holds ``calibration_after``, the configuration's
``calibration`` section an admin's acceptance writes (pins, initial lengths
and LVDT gains composed with those in use), and for the full method the
instrument frame, which belongs to the instrument, not to the box.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from pydantic import BaseModel, ConfigDict, Field

from control_worker.calibration.box_model import BoxModel
from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.calibration.full import (FullCalibrationSettings, KinematicModel, design_poses, identify,
                                             parameter_names)
from control_worker.calibration.procedure import CalibrationSettings, iterate, move_requests, reading, stops
from control_worker.calibration.sensitivity import compute_sensitivity
from control_worker.calibration.stop_records import StopCounter
from control_worker.calibration.verification import cartesian_capacity, default_amplitudes
from control_worker.calibration.verification_plan import (check_verification, held_out_poses,
                                                          verification_requests, within_limits)
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import ACTUATOR_NAMES

Plan = Generator[tuple, object, dict]


class VerificationSettings(BaseModel):
    """The fresh verification runs of a calibration plan (before and after)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    poses: int = Field(6, ge=1, le=50, description="held-out combined poses")
    samples: int = Field(50, ge=2, le=10_000, description="external readings averaged per stop")
    step: RampHoldSettings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2)
    seed: int = Field(0, description="seed of the held-out poses (+ verification_plan.HELD_OUT_SEED)")


class Verification:
    """The single-axis amplitudes and held-out poses of one plan, checked against the limits."""

    def __init__(self, runner: StepRunner, settings: VerificationSettings):
        geometry = runner.kinematics.geometry
        self.runner, self.settings = runner, settings
        self.amplitudes = default_amplitudes(geometry)
        self.capacity = cartesian_capacity(geometry)
        self.held_out = held_out_poses(runner, settings.poses, settings.seed)
        check_verification(runner, self.model_in_use(), self.amplitudes, self.held_out)

    def model_in_use(self) -> BoxModel:
        """The runner's geometry, readings taken as true, instrument in box axes."""
        kin = self.runner.kinematics
        return BoxModel(kin.geometry, kin.control_point_m)

    def run(self, model: BoxModel, counter: StopCounter, phase: str) -> Generator:
        """Requests; returns the (single-axis, held-out) results on ``model``."""
        s = self.settings
        return (yield from verification_requests(self.runner, model, self.amplitudes, self.capacity,
                                                 self.held_out, s.step, s.samples, counter, phase))


def tables(before, after) -> dict:
    """Report Tables 4.7-4.8 and the held-out errors, before and after (SI; crosstalk in
    the report's mm and degree ratios). ``before`` and ``after``: (single-axis, held-out)."""
    (axes_before, held_before), (axes_after, held_after) = before, after
    return {"axes": ["x", "y", "z", "rx", "ry", "rz"],
            "table_4_7_crosstalk": {"before": axes_before.crosstalk.tolist(),
                                    "after": axes_after.crosstalk.tolist(),
                                    "mean_before": axes_before.mean_crosstalk,
                                    "mean_after": axes_after.mean_crosstalk},
            "table_4_8_accuracy": {"amplitudes": axes_before.amplitudes.tolist(),
                                   "capacity": axes_before.capacity.tolist(),
                                   "max_error_before": axes_before.max_error.tolist(),
                                   "max_error_after": axes_after.max_error.tolist(),
                                   "percent_full_stroke_before": axes_before.max_error_percent_full_stroke.tolist(),
                                   "percent_full_stroke_after": axes_after.max_error_percent_full_stroke.tolist()},
            "verification_poses": held_before.poses.tolist(),
            "verification_percent_full_stroke_before": held_before.max_error_percent_full_stroke.tolist(),
            "verification_percent_full_stroke_after": held_after.max_error_percent_full_stroke.tolist(),
            "verification_before": {**axes_before.to_dict(), "held_out": held_before.to_dict()},
            "verification_after": {**axes_after.to_dict(), "held_out": held_after.to_dict()}}


def length_table(before, after) -> dict:
    """Report Table 4.6: the initial lengths before and after and their change, m."""
    before, after = np.asarray(before, dtype=float), np.asarray(after, dtype=float)
    return {"actuators": list(ACTUATOR_NAMES), "before_m": before.tolist(), "after_m": after.tolist(),
            "change_m": (after - before).tolist()}


def gains_in_use(runner: StepRunner) -> np.ndarray:
    """The LVDT gains the runner's DAQ corrects (zeros without a correction)."""
    return runner.daq.gains.copy() if isinstance(runner.daq, GainCorrectedDaq) else np.zeros(6)


def calibration_section(geometry, gains: np.ndarray, in_use: dict | None, pins: bool) -> dict:
    """The ``calibration`` section of the configuration after the update."""
    out = {key: value for key, value in (in_use or {}).items() if value is not None}
    out["initial_lengths_m"] = geometry.initial_lengths_m.tolist()
    if pins:
        out["base_pins_m"] = geometry.base_pins_m.tolist()
        out["platform_pins_m"] = geometry.platform_pins_m.tolist()
    if pins or np.any(gains):
        out["lvdt_gains"] = gains.tolist()
    return out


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


def lengths_calibration(runner: StepRunner, settings: CalibrationSettings,
                        verification: VerificationSettings | None = None, in_use: dict | None = None) -> Plan:
    """Iterate steps 4-7 of report §4.3.4 (Eqs. 4.15-4.28, l̄ ← l̄ + εl by Eq. 4.19) as requests.

    Stops by the rules of :func:`procedure.calibrate`. Raises
    :class:`CalibrationError` (rank, condition) or a :class:`LimitViolation`
    (paths or verification beyond the limits) at once, before returning the
    plan. The plan returns the pending result: the starting and calibrated
    initial lengths (m), the εu table per path before (first iteration) and
    after (the last iteration, measured at the lengths the ones before it
    found), the sensitivity matrices (Table 4.2 layout), the iteration history,
    with ``verification`` the verification tables (:func:`tables`), and
    ``calibration_after`` (``in_use``: the configuration's calibration section now).
    """
    first = _checked(runner, settings)
    checks = None if verification is None else Verification(runner, verification)
    return _iterate(runner, settings, runner.kinematics.geometry, first, checks, in_use)


def stroke_stops(runner: StepRunner, settings: CalibrationSettings, in_use: dict | None = None) -> Plan:
    """One pass over the paths for an external instrument whose readings are imported later.

    Checks as :func:`lengths_calibration`. The plan returns the stop table
    (state "awaiting-import"): per stop its number, the path (None at zero
    stroke) and the LVDT strokes averaged there with their standard error;
    :func:`csv_import.apply_import` completes it with the instrument's CSV.
    """
    first = _checked(runner, settings)
    return _stroke_table(runner, settings, first, in_use)


def _stroke_table(runner: StepRunner, settings: CalibrationSettings, first, in_use: dict | None) -> Plan:
    zeros, at_paths = yield from stops(runner, first.paths_m, settings, StopCounter("lengths"))
    table = []
    for k, zero in enumerate(zeros):
        table.append({"stop": 2 * k, "path": None, "strokes_m": zero.strokes.tolist(),
                      "stroke_error_m": zero.stroke_error.tolist()})
        if k < len(at_paths):
            table.append({"stop": 2 * k + 1, "path": k, "strokes_m": at_paths[k].strokes.tolist(),
                          "stroke_error_m": at_paths[k].stroke_error.tolist()})
    return {"state": "awaiting-import", "method": "lengths",
            "initial_lengths_before_m": runner.kinematics.geometry.initial_lengths_m.tolist(),
            "calibration_before": in_use, "paths_m": first.paths_m.tolist(), "stops": table}


def _iterate(runner: StepRunner, settings: CalibrationSettings, nominal, first, checks: Verification | None,
             in_use: dict | None) -> Plan:
    counter = StopCounter("lengths")
    before = None if checks is None else (yield from checks.run(checks.model_in_use(), counter, "verification-before"))
    geometry, history = yield from iterate(runner, settings, nominal, first.paths_m, counter)
    out = {"state": "pending", "method": "lengths",
           "initial_lengths_before_m": nominal.initial_lengths_m.tolist(),
           "initial_lengths_after_m": geometry.initial_lengths_m.tolist(),
           "calibration_after": calibration_section(geometry, np.zeros(6), in_use, pins=False),
           "table_4_6_initial_lengths": length_table(nominal.initial_lengths_m, geometry.initial_lengths_m),
           "paths_m": first.paths_m.tolist(), "sensitivity": first.matrices.tolist(),
           "rank": first.rank, "condition_number": first.condition_number,
           "cartesian_errors_before": history[0].cartesian_errors.tolist(),
           "cartesian_errors_after": history[-1].cartesian_errors.tolist(),
           "error_norm_before": history[0].error_norm, "error_norm_after": history[-1].error_norm,
           "iteration_history": [it.to_dict() for it in history], "stops_journaled": counter.count}
    if checks is not None:
        after_model = BoxModel(geometry, runner.kinematics.control_point_m)
        check_verification(runner, after_model, checks.amplitudes, checks.held_out)
        after = yield from checks.run(after_model, counter, "verification-after")
        out["verification"] = tables(before, after)
        out["stops_journaled"] = counter.count
    return out


# ---- the full kinematic calibration --------------------------------------------------------------
def full_calibration(runner: StepRunner, settings: FullCalibrationSettings,
                     verification: VerificationSettings | None = None, in_use: dict | None = None,
                     truth=None) -> Plan:
    """The full kinematic calibration on the box as requests.

    Designs the D-optimal poses among candidates within the limit bands
    (``("compute", ...)``), verifies on the model in use, drives the poses as
    stroke steps of the nominal inverse and reads LVDTs and instrument at each,
    identifies θ (Levenberg-Marquardt, rank and condition checks: a
    :class:`CalibrationError` ends the plan, nothing pending) and verifies on
    the identified model. The verification is checked against the limits
    before returning the plan. ``truth`` (the simulation's θ relative to the
    model in use, or None) goes into the parameter table as ``true``.
    """
    checks = None if verification is None else Verification(runner, verification)
    return _full(runner, settings, checks, in_use, truth)


def _designed(runner: StepRunner, model: KinematicModel, settings: FullCalibrationSettings) -> Generator:
    """Requests: the D-optimal poses within the limit bands, checked as a path; returns them."""
    poses = yield ("compute", lambda: design_poses(model, settings, lambda p: within_limits(runner, p)))
    runner.limits.check_path(poses, runner.kinematics.inverse_many(poses), runner.time_s)
    return poses


def _identification_stops(runner: StepRunner, poses: np.ndarray, settings: FullCalibrationSettings,
                          counter: StopCounter) -> Generator:
    """Requests: each pose by stroke steps of the inverse in use, read, journaled; back to
    zero stroke. Returns the :class:`Reading` and the time (s) of every stop; before each,
    ``("progress", k, n, "pose")`` for the worker's status."""
    readings, times = [], []
    for k, target in enumerate(runner.kinematics.inverse_many(poses), 1):
        yield ("progress", k, len(poses), "pose")
        result = yield from move_requests(runner, target, settings.step, cartesian=False)
        readings.append(reading(*(yield ("read", settings.samples))))
        times.append(runner.time_s)
        yield counter.record(result, readings[-1], "identification")
    yield from move_requests(runner, np.zeros(6), settings.step, cartesian=False)
    return readings, times


def full_result(model: KinematicModel, poses: np.ndarray, identification, gains_before: np.ndarray,
                in_use: dict | None, truth) -> tuple[dict, BoxModel]:
    """The pending result of an identification from ``model`` (the geometry in use), and
    the updated :class:`BoxModel`. ``gains_before``: the LVDT gains the readings were
    corrected by; ``truth``: the simulation's θ or None."""
    theta = identification.theta
    updated = BoxModel(model.geometry(theta), model.control_point_m, theta[42:48].copy(), theta[48:54].copy())
    gains = (1.0 + np.asarray(gains_before)) * (1.0 + updated.lvdt_gains) - 1.0
    parameters = [{"name": name, "identified": float(theta[k]), "identifiable": bool(identification.identifiable[k]),
                   **({} if truth is None else {"true": float(truth[k])})}
                  for k, name in enumerate(parameter_names())]
    out = {"state": "pending", "method": "full",
           "initial_lengths_before_m": model.nominal.initial_lengths_m.tolist(),
           "initial_lengths_after_m": updated.geometry.initial_lengths_m.tolist(),
           "calibration_after": calibration_section(updated.geometry, gains, in_use, pins=True),
           "table_4_6_initial_lengths": length_table(model.nominal.initial_lengths_m,
                                                     updated.geometry.initial_lengths_m),
           "instrument_frame": {"offset_m": updated.instrument_frame[:3].tolist(),
                                "angles_rad": updated.instrument_frame[3:].tolist(),
                                "note": "the external instrument's frame in box axes (with its constant "
                                        "bias): a property of the instrument, not of the box"},
           "parameters": parameters, "identification_poses": np.asarray(poses).tolist(),
           "identification_rank": identification.rank,
           "identification_condition_number": identification.condition_number,
           "null_space_dimension": int(identification.null_space.shape[1]),
           "residual_rms_m": identification.residual_rms_m, "solver_iterations": identification.iterations}
    return out, updated


def identify_readings(model: KinematicModel, readings, settings: FullCalibrationSettings):
    """:func:`full.identify` of the stops' :class:`Reading`, weighted by their standard errors."""
    return identify(model, [r.pose for r in readings], [r.strokes for r in readings], settings,
                    [r.pose_error for r in readings], [r.stroke_error for r in readings])


def _full(runner: StepRunner, settings: FullCalibrationSettings, checks: Verification | None,
          in_use: dict | None, truth) -> Plan:
    kin = runner.kinematics
    model = KinematicModel(kin.geometry, kin.control_point_m)
    poses = yield from _designed(runner, model, settings)
    counter = StopCounter("full")
    before = None if checks is None else (yield from checks.run(checks.model_in_use(), counter, "verification-before"))
    readings, _ = yield from _identification_stops(runner, poses, settings, counter)
    identification = yield ("compute", lambda: identify_readings(model, readings, settings))
    out, updated = full_result(model, poses, identification, gains_in_use(runner), in_use, truth)
    out["stops_journaled"] = counter.count
    if checks is not None:
        check_verification(runner, updated, checks.amplitudes, checks.held_out)
        after = yield from checks.run(updated, counter, "verification-after")
        out["verification"] = tables(before, after)
        out["stops_journaled"] = counter.count
    return out


def full_stroke_stops(runner: StepRunner, settings: FullCalibrationSettings, in_use: dict | None = None) -> Plan:
    """The full method's poses for an external instrument whose readings are imported later.

    Designs and drives the poses as :func:`full_calibration` does (the limits
    apply) and returns the stop table (state "awaiting-import"): per stop its
    number, time (s), the pose aimed at and the LVDT strokes averaged there
    with their standard error; :func:`csv_import.full_import` identifies from
    the instrument's CSV. There is no verification: it needs the instrument live.
    """
    return _full_stops(runner, settings, in_use)


def _full_stops(runner: StepRunner, settings: FullCalibrationSettings, in_use: dict | None) -> Plan:
    kin = runner.kinematics
    poses = yield from _designed(runner, KinematicModel(kin.geometry, kin.control_point_m), settings)
    counter = StopCounter("full")
    readings, times = yield from _identification_stops(runner, poses, settings, counter)
    table = [{"stop": k, "time_s": t, "pose": pose.tolist(), "strokes_m": r.strokes.tolist(),
              "stroke_error_m": r.stroke_error.tolist()} for k, (pose, r, t) in enumerate(zip(poses, readings, times))]
    return {"state": "awaiting-import", "method": "full",
            "initial_lengths_before_m": kin.geometry.initial_lengths_m.tolist(), "calibration_before": in_use,
            "gains_before": gains_in_use(runner).tolist(), "settings": settings.model_dump(mode="json"),
            "stops": table, "stops_journaled": counter.count}


def computation(function) -> Plan:
    """A plan of one ``("compute", function)`` request: returns its value (off the control loop)."""
    return (yield ("compute", function))
