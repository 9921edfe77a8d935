"""The worker's configuration: one validated document (JSON file or the embedded default)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from control_worker.calibration.corrected_daq import MAX_GAIN_ERROR
from control_worker.control.auto_balance import AutoBalanceSettings
from control_worker.control.mixed_mode import MixedModeSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import Geometry, preset
from control_worker.hardware.config import Hardware, SimulatedHardware
from control_worker.limit_settings import LimitSettings


MIN_HEARTBEAT_TIMEOUT_S = 0.5


Six = tuple[float, float, float, float, float, float]
Pins = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float],
             tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
MAX_PIN_CORRECTION_M = 0.01    # a pin further than this from its drawing is a wrong preset, not a calibration


class CalibratedGeometry(BaseModel):
    """The box's geometry as an accepted external calibration left it (report §4.3).

    The six-length method (§4.3-4.4) sets ``initial_lengths_m`` only; the full
    kinematic calibration (``control_worker.calibration.full``) also the pins
    and the LVDT gains. The instrument frame it identifies is a property of the
    instrument, kept with the calibration's result, not here.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    initial_lengths_m: Six = Field(description="l̄ per actuator after Eq. 4.19, m")
    base_pins_m: Pins | None = Field(None, description="q0j per actuator, box frame, m; None: the preset's")
    platform_pins_m: Pins | None = Field(None, description="p0j per actuator, box frame, m; None: the preset's")
    lvdt_gains: Six | None = Field(
        None, description="g_j, LVDT reading = (1 + g_j)·stroke; the worker divides the readings by 1 + g_j "
                          f"(|g_j| ≤ {MAX_GAIN_ERROR}); None: no correction")

    @field_validator("initial_lengths_m")
    @classmethod
    def _positive(cls, lengths: tuple[float, ...]) -> tuple[float, ...]:
        if min(lengths) <= 0:
            raise ValueError("initial lengths are positive, in metres")
        return lengths

    @field_validator("lvdt_gains")
    @classmethod
    def _bounded_gains(cls, gains: Six | None) -> Six | None:
        if gains is not None and max(abs(g) for g in gains) > MAX_GAIN_ERROR:
            raise ValueError(f"LVDT gain errors are within ±{MAX_GAIN_ERROR} (a relative error, not a "
                             "volts-to-metres factor)")
        return gains

    def check_pins(self, nominal: Geometry) -> None:
        """Raise ValueError when a pin is more than ``MAX_PIN_CORRECTION_M`` from ``nominal``'s."""
        for name, pins, drawing in (("base_pins_m", self.base_pins_m, nominal.base_pins_m),
                                    ("platform_pins_m", self.platform_pins_m, nominal.platform_pins_m)):
            if pins is not None and np.max(np.abs(np.array(pins) - drawing)) > MAX_PIN_CORRECTION_M:
                raise ValueError(f"calibration {name}: a pin more than {MAX_PIN_CORRECTION_M * 1e3:g} mm "
                                 f"from the {nominal.name} drawing")

    def geometry(self, nominal: Geometry) -> Geometry:
        """``nominal`` with this calibration's pins (when given) and initial lengths."""
        return Geometry(nominal.name,
                        nominal.base_pins_m if self.base_pins_m is None else np.array(self.base_pins_m),
                        nominal.platform_pins_m if self.platform_pins_m is None else np.array(self.platform_pins_m),
                        nominal.stroke_limit_m, nominal.force_capacity_n, np.array(self.initial_lengths_m))


class MixedModeConfig(MixedModeSettings):
    """The worker's mixed-mode settings and the stiffness mixed mode starts from
    when none was measured in this worker session (``measure_stiffness``)."""

    initial_stiffness: list[list[float]] | None = Field(
        None, description="6x6 stiffness Jacobian at the control point (N/m, N/rad, N·m/m, N·m/rad) entered "
                          "by the user; None: measure one before a mixed step")

    @field_validator("initial_stiffness")
    @classmethod
    def _six_by_six(cls, value: list[list[float]] | None) -> list[list[float]] | None:
        if value is None:
            return None
        k = np.array(value, dtype=float)
        if k.shape != (6, 6) or not np.all(np.isfinite(k)):
            raise ValueError("initial_stiffness must be a finite 6x6 matrix (rows x, y, z, rx, ry, rz)")
        if np.any(np.diag(k) <= 0):
            raise ValueError("initial_stiffness needs a positive diagonal (a specimen that resists each DOF)")
        return value


class WorkerConfig(BaseModel):
    """Hardware, controller settings and safety timing of one worker (SI units).

    ``hardware`` says once what is behind the DAQ (:mod:`control_worker.hardware.config`).
    A document of the old shape, the simulated box at the top level as ``box``,
    is read as ``hardware`` of kind ``simulated`` (saved configurations and
    worker-config.json files from before the ``hardware`` section).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    hardware: Hardware = Field(SimulatedHardware(), description="what is behind the DAQ: the simulated box or a "
                               "real box's driver (docs/hardware.md); a change needs a worker restart")
    control_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ramp_hold: RampHoldSettings = RampHoldSettings()
    mixed_mode: MixedModeConfig = MixedModeConfig()
    auto_balance: AutoBalanceSettings = AutoBalanceSettings()
    limits: LimitSettings | None = Field(
        None, description="limit bands and interlocks; None: the box preset's tight defaults")
    calibration: CalibratedGeometry | None = Field(
        None, description="the accepted calibration; None: the box preset's nominal geometry")
    restart_pressure: Literal["off", "low"] = Field(
        "low", description="the highest pressure a worker that restarts holding (after an unclean exit, or "
                           "with trips latched) leaves on: high is lowered to this until the operator's "
                           "fault_reset and a new pressure request")
    heartbeat_timeout_s: float = Field(
        2.0, ge=0, description="no backend heartbeat for this long: hold. 0 disables the watchdog "
                               "(bench tests without a backend; the backend lets only an admin set it); "
                               f"otherwise at least {MIN_HEARTBEAT_TIMEOUT_S} s")

    @model_validator(mode="before")
    @classmethod
    def _box_as_hardware(cls, document):
        """The old shape ``{"box": {...}}`` as ``{"hardware": {"kind": "simulated", ...}}``."""
        if not isinstance(document, dict) or "box" not in document:
            return document
        if "hardware" in document:
            raise ValueError("'box' is the old name of the simulated 'hardware': give one of them, not both")
        box = document["box"]
        if isinstance(box, BaseModel):          # WorkerConfig(box=SimulatedBoxConfig(...))
            box = box.model_dump()
        if not isinstance(box, dict):
            raise ValueError("'box' (the old shape of 'hardware') must be an object")
        migrated = {key: value for key, value in document.items() if key != "box"}
        migrated["hardware"] = {"kind": "simulated", **box}
        return migrated

    @model_validator(mode="before")
    @classmethod
    def _stiffness_in_mixed_mode(cls, document):
        """The old top-level ``initial_stiffness`` as ``mixed_mode.initial_stiffness``."""
        if not isinstance(document, dict) or "initial_stiffness" not in document:
            return document
        migrated = {key: value for key, value in document.items() if key != "initial_stiffness"}
        mixed = migrated.get("mixed_mode", {})
        if isinstance(mixed, BaseModel):
            mixed = mixed.model_dump()
        if not isinstance(mixed, dict):
            return document             # refused as it stands: mixed_mode must be an object
        mixed = dict(mixed)
        if mixed.get("initial_stiffness") is not None and document["initial_stiffness"] is not None:
            raise ValueError("'initial_stiffness' is the old place of 'mixed_mode.initial_stiffness': give one")
        if document["initial_stiffness"] is not None:
            mixed["initial_stiffness"] = document["initial_stiffness"]
        migrated["mixed_mode"] = mixed
        return migrated

    @field_validator("calibration")
    @classmethod
    def _pins_near_drawing(cls, calibration: CalibratedGeometry | None,
                           info: ValidationInfo) -> CalibratedGeometry | None:
        hardware = info.data.get("hardware")          # absent when the hardware itself was invalid
        if calibration is not None and hardware is not None:
            calibration.check_pins(preset(hardware.preset))
        return calibration

    @field_validator("heartbeat_timeout_s")
    @classmethod
    def _watchdog_floor(cls, value: float) -> float:
        if 0 < value < MIN_HEARTBEAT_TIMEOUT_S:
            raise ValueError(f"0 (watchdog off) or at least {MIN_HEARTBEAT_TIMEOUT_S} s, not {value:g} s "
                             "(a shorter one holds the box on a scheduling hiccup of the backend)")
        return value

    @field_validator("limits")
    @classmethod
    def _within_ratings(cls, limits: LimitSettings | None, info: ValidationInfo) -> LimitSettings | None:
        hardware = info.data.get("hardware")          # absent when the hardware itself was invalid
        if limits is not None and hardware is not None:
            limits.check_ratings(preset(hardware.preset))
        return limits

    def geometry(self) -> Geometry:
        """The geometry the controller's kinematics use: the preset's, calibrated if accepted."""
        nominal = preset(self.hardware.preset)
        return nominal if self.calibration is None else self.calibration.geometry(nominal)

    def lvdt_gains(self) -> tuple[float, ...] | None:
        """The accepted LVDT gain errors g_j, or None (no correction)."""
        return None if self.calibration is None else self.calibration.lvdt_gains

    def limit_settings(self) -> LimitSettings:
        """The limits in force: ``limits``, or the box preset's defaults."""
        return self.limits or LimitSettings.for_preset(self.hardware.preset)

    def starting_stiffness(self) -> np.ndarray | None:
        """(6, 6) stiffness entered in the configuration (``mixed_mode.initial_stiffness``),
        or None: the worker then starts mixed mode only from one it measured."""
        k = self.mixed_mode.initial_stiffness
        return None if k is None else np.array(k, dtype=float)

    @classmethod
    def load(cls, path: str | Path | None) -> WorkerConfig:
        """From a JSON file, or the embedded default when ``path`` is None."""
        if path is None:
            return cls()
        try:
            document = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot read configuration {path}: {exc}") from None
        return cls.model_validate(document)
