"""The worker's calibration commands: run one, complete it from imported readings,
show or discard the result awaiting an admin (loop thread)."""

from __future__ import annotations

from control_worker.calibration.csv_import import apply_import, full_import
from control_worker.calibration.full import FullCalibrationSettings
from control_worker.calibration.plan import (computation, full_calibration, full_stroke_stops, gains_in_use,
                                             lengths_calibration, stroke_stops)
from control_worker.calibration.procedure import CalibrationSettings
from control_worker.calibration.simulated_truth import simulated_parameters
from control_worker.worker.errors import CommandError
from control_worker.worker.params import Calibrate, Import


class CalibrationCommands:
    """``calibrate``, ``calibration_import``, ``calibration_status``, ``calibration_reject``."""

    def _calibrate(self, params: dict) -> dict:
        """Start a calibration through the step machinery.

        ``method`` "lengths": the report's six-length method; "full": the full
        kinematic calibration (pins, lengths, LVDT gains, instrument frame).
        Both verify before and after (``verification``; null: not at all).
        Refused before any motion when the box has no external instrument (with
        ``instrument: "simulated"``), the paths are not identifiable or the
        paths or verification poses are beyond the limits. With ``instrument:
        "import"`` only the stops' strokes are kept, for
        :meth:`_calibration_import` (no verification: it needs the instrument live). A previous result not yet accepted is
        discarded once the new one has started.
        """
        request = Calibrate.model_validate(params)
        if request.instrument == "simulated" and self._external_instrument() is None:
            raise CommandError("not-supported", "this DAQ has no simulated external instrument: "
                               "use instrument 'import' and calibration_import")
        self._require_motion_allowed()
        in_use = None if self.config.calibration is None else self.config.calibration.model_dump(mode="json")
        if request.method == "full":
            defaults = FullCalibrationSettings()
            settings = FullCalibrationSettings(poses=request.poses, seed=request.seed, samples=request.samples,
                                               step=request.step or defaults.step,
                                               max_condition=request.max_condition)
            truth = simulated_parameters(self.daq, self.runner.kinematics.geometry, gains_in_use(self.runner))
            plan = (full_calibration(self.runner, settings, request.verification, in_use, truth)
                    if request.instrument == "simulated" else full_stroke_stops(self.runner, settings, in_use))
        else:
            settings = CalibrationSettings(paths_m=request.paths_m, samples=request.samples,
                                           max_iterations=request.max_iterations,
                                           step=request.step or CalibrationSettings().step)
            plan = (lengths_calibration(self.runner, settings, request.verification, in_use)
                    if request.instrument == "simulated" else stroke_stops(self.runner, settings, in_use))
        result = self._start_plan("calibrate", plan)
        self.calibration = None
        return result

    def _external_instrument(self):
        """The simulated box's external pose measurement (m, rad), or None on other DAQs."""
        return getattr(getattr(self.daq, "box", None), "measure_pose_externally", None)

    def _calibration_import(self, params: dict) -> dict:
        """Complete an ``awaiting-import`` calibration with the instrument's CSV
        (:mod:`control_worker.calibration.csv_import`); a bad CSV changes nothing.
        The full method identifies as a plan of its own (``calibration_status``
        "running", then "pending"; an identification that fails its checks ends it
        with the stops still awaiting their readings)."""
        text = Import.model_validate(params).csv
        if self.calibration is None or self.calibration["state"] != "awaiting-import":
            raise CommandError("no-calibration", "no calibration is waiting for imported readings")
        kinematics = self.runner.kinematics
        if kinematics.geometry.initial_lengths_m.tolist() != self.calibration["initial_lengths_before_m"]:
            raise CommandError("unsafe", "the geometry changed since the strokes were taken: calibrate again")
        if self.calibration["method"] == "full":
            if gains_in_use(self.runner).tolist() != self.calibration["gains_before"]:
                raise CommandError("unsafe", "the LVDT gains changed since the strokes were taken: calibrate again")
            if self.plan is not None:
                raise CommandError("busy", f"busy ({self.phase}); cancel first")
            truth = simulated_parameters(self.daq, kinematics.geometry, gains_in_use(self.runner))
            identified = full_import(self.calibration, text, kinematics.geometry, kinematics.control_point_m, truth)
            return self._start_plan("calibrate", computation(identified))   # identified off the loop
        self.calibration = apply_import(self.calibration, text, kinematics.geometry, kinematics.control_point_m)
        return {"state": "pending", "error_norm_before": self.calibration["error_norm_before"],
                "error_norm_after": self.calibration["error_norm_after"]}

    def _calibration_status(self, params: dict) -> dict:
        """The calibration awaiting acceptance (``state`` "pending"), running, or none."""
        if self.plan_name == "calibrate":
            return {"state": "running", "phase": self.phase}
        return self.calibration or {"state": "none"}

    def _calibration_reject(self, params: dict) -> dict:
        """Discard the pending calibration; the geometry in use stays."""
        if self.calibration is None:
            raise CommandError("no-calibration", "no calibration is pending")
        self.calibration = None
        return {"state": "none"}
