"""The worker's configuration commands: adopt a new configuration (idle, every check
before any change) and restart the timing statistics (loop thread)."""

from __future__ import annotations

import numpy as np

from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.kinematics import Kinematics
from control_worker.limit_settings import describe_violations
from control_worker.worker.clock import TimingStats
from control_worker.worker.config import CalibratedGeometry, WorkerConfig
from control_worker.worker.errors import CommandError


class ConfigCommands:
    """``load_config`` and ``reset_timing``."""

    def _load_config(self, params: dict) -> dict:
        """Adopt a new configuration, idle only; every check comes before any change."""
        new = WorkerConfig.model_validate(params.get("config", {}))
        kinematics = None
        if new.hardware != self.config.hardware or new.control_point_m != self.config.control_point_m:
            if self.daq.pressure is not Pressure.OFF or self.runner.activity is not None:
                raise CommandError("unsafe", "the box or control point changes only with pressure off and idle")
            if new.hardware != self.config.hardware:
                raise CommandError("restart-required", "different hardware needs a worker restart")
            kinematics = Kinematics(new.geometry(), new.control_point_m)
        if self.runner.activity is not None:
            raise CommandError("busy", "configuration changes wait until the box is idle")
        if kinematics is None and new.calibration != self.config.calibration:
            if self.plan is not None:
                raise CommandError("busy", f"a calibration change waits until the box is idle ({self.phase})")
            kinematics = Kinematics(new.geometry(), new.control_point_m)
        gains_change = new.lvdt_gains() != self.config.lvdt_gains()
        if gains_change and (self.safety.fault or self.runner.stopped or self.runner.limits.latched):
            raise CommandError("fault", "LVDT gains change only with no fault or trip latched: reset first")
        accepted = (self.calibration is not None and new.calibration is not None
                    and self.calibration.get("calibration_after") is not None
                    and new.calibration == CalibratedGeometry.model_validate(self.calibration["calibration_after"]))
        limits = new.limit_settings().build(preset(new.hardware.preset))
        limits.restore_latched(self.runner.limits.latched_state())     # new limits never clear a trip
        strokes, forces, pose, loads = self.runner.measured
        if gains_change:                # the strokes as the new gains will read them
            strokes = (np.array(strokes) * _gain_scale(self.runner.daq) / _gain_scale(self._controller_daq(new))
                       ).tolist()
            kinematics = kinematics or self.runner.kinematics
        if kinematics is not None:              # the pose and loads at the new control point or units
            pose = kinematics.forward(strokes, guess=pose)
            loads = kinematics.loads_to_cartesian(forces, pose)
        if violated := describe_violations(limits, strokes, forces, pose, loads):
            raise CommandError("limits-violated", "the present state is already outside the new limits: "
                               f"{'; '.join(violated)}; move inside them first or widen them")
        if gains_change:                # a new controller in the new units, holding the same raw command
            self._take_over_in_new_units(self._controller_daq(new), kinematics, limits, new.ramp_hold)
        elif kinematics is not None:
            self.runner.set_kinematics(kinematics)
        if new.control_point_m != self.config.control_point_m:
            self.measured_stiffness = None      # measured about the old control point
        self.config = new
        self.runner.limits = limits
        self.runner.settings = new.ramp_hold
        self.mixed = None
        if accepted:
            self.calibration = None             # the pending calibration, accepted
        return {"loaded": True}

    def _take_over_in_new_units(self, daq, kinematics: Kinematics, limits, settings: RampHoldSettings) -> None:
        """A new controller on ``daq`` (other LVDT gains): the command written so far,
        and the balanced servo offset, converted into its units, so the DAQ outputs
        the same command and nothing moves; the target is the strokes read now.
        Steps and time carry on."""
        old = self.runner
        ratio = _gain_scale(old.daq) / _gain_scale(daq)       # old units -> new units
        runner = StepRunner(daq, kinematics, limits, settings)
        runner.command = (np.array(old.command) * ratio).tolist()
        runner.integrator = np.array(runner.command) - runner.target_strokes
        runner.balance_offset = old.balance_offset * ratio
        runner.step_count, runner.time_s = old.step_count, old.time_s
        self.runner = runner

    def _reset_timing(self, params: dict) -> dict:
        """Start the timing statistics afresh (e.g. after start-up)."""
        self.timing = TimingStats()
        return {"reset": True}


def _gain_scale(daq) -> np.ndarray:
    """1 + g_j of a :class:`GainCorrectedDaq`, ones for any other DAQ."""
    return 1.0 + daq.gains if isinstance(daq, GainCorrectedDaq) else np.ones(6)
