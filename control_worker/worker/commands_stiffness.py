"""The worker's stiffness commands: measure the specimen's stiffness, and the K mixed
mode starts from (loop thread)."""

from __future__ import annotations

import logging

import numpy as np

from control_worker.control.mixed_mode import MixedModeController
from control_worker.control.stiffness_probe import StiffnessMeasurement, StiffnessProbe, StiffnessProbeSettings
from control_worker.worker import plans
from control_worker.worker.errors import CommandError

log = logging.getLogger(__name__)


class StiffnessCommands:
    """``measure_stiffness``, ``stiffness_status``, and the mixed-mode controller they feed."""

    def _mixed(self) -> MixedModeController:
        if self.mixed is None:
            self.mixed = MixedModeController(self.runner, self._initial_stiffness(), self.config.mixed_mode)
        return self.mixed

    def _initial_stiffness(self) -> np.ndarray:
        """The K mixed mode starts from: the last measured in this session, else the
        configuration's ``mixed_mode.initial_stiffness``; never the plant's model."""
        if self.measured_stiffness is not None:
            return self.measured_stiffness
        configured = self.config.starting_stiffness()
        if configured is None:
            raise CommandError("no-stiffness", "mixed mode needs an initial stiffness: measure one "
                               "(measure_stiffness) or enter mixed_mode.initial_stiffness in the configuration")
        return configured

    def _measure_stiffness(self, params: dict) -> dict:
        """Start the stiffness probe (:mod:`control_worker.control.stiffness_probe`)
        around the present target pose; probes beyond the limits are refused here,
        before anything moves. The result is journaled as a ``stiffness-probe``
        record and, when usable, is the K the next mixed step starts from."""
        settings = StiffnessProbeSettings.model_validate(params)
        self._require_motion_allowed()
        probe = StiffnessProbe(self.runner.kinematics, self.runner.limits, settings)
        start, loads = self.runner.target_pose, self.runner.measured[3]
        probe.check(start, loads)
        return self._start_plan("measure_stiffness", plans.measure_stiffness(probe, start, loads))

    def _adopt_stiffness(self, measurement: StiffnessMeasurement) -> None:
        self.stiffness_measurement = measurement.to_dict()
        if not measurement.usable:
            log.warning("stiffness probe: not kept (%s)", "; ".join(measurement.warnings))
            return
        self.measured_stiffness, self.mixed = measurement.stiffness, None
        self.shm.values["stiffness"][0] = measurement.stiffness     # what a remote coordinator is given

    def _stiffness_status(self, params: dict) -> dict:
        """Where mixed mode's first K comes from ("measured", "configured" or
        "none"), that K, and the last measurement's record (or None)."""
        configured = self.config.starting_stiffness()
        source, k = (("measured", self.measured_stiffness) if self.measured_stiffness is not None
                     else ("configured", configured) if configured is not None else ("none", None))
        return {"source": source, "stiffness": None if k is None else k.tolist(),
                "measurement": self.stiffness_measurement}
