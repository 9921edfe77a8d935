"""The worker's configuration: one validated document (JSON file or the embedded default)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from control_worker.control.auto_balance import AutoBalanceSettings
from control_worker.control.mixed_mode import MixedModeSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import Geometry, preset
from control_worker.limit_settings import LimitSettings
from control_worker.simulation.config import SimulatedBoxConfig


MIN_HEARTBEAT_TIMEOUT_S = 0.5


class CalibratedGeometry(BaseModel):
    """The box's geometry as an accepted external calibration left it (report §4.3)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    initial_lengths_m: tuple[float, float, float, float, float, float] = Field(
        description="l̄ per actuator after Eq. 4.19, m")

    @field_validator("initial_lengths_m")
    @classmethod
    def _positive(cls, lengths: tuple[float, ...]) -> tuple[float, ...]:
        if min(lengths) <= 0:
            raise ValueError("initial lengths are positive, in metres")
        return lengths


class WorkerConfig(BaseModel):
    """Box, controller settings and safety timing of one worker (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    box: SimulatedBoxConfig = SimulatedBoxConfig()
    control_point_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ramp_hold: RampHoldSettings = RampHoldSettings()
    mixed_mode: MixedModeSettings = MixedModeSettings()
    auto_balance: AutoBalanceSettings = AutoBalanceSettings()
    initial_stiffness: list[list[float]] | None = Field(
        None, description="6x6 start of the stiffness Jacobian; default: the specimen's elastic one")
    limits: LimitSettings | None = Field(
        None, description="limit bands and interlocks; None: the box preset's tight defaults")
    calibration: CalibratedGeometry | None = Field(
        None, description="the accepted calibration; None: the box preset's nominal geometry")
    heartbeat_timeout_s: float = Field(
        2.0, ge=0, description="no backend heartbeat for this long: hold. 0 disables the watchdog "
                               "(bench tests without a backend; the backend lets only an admin set it); "
                               f"otherwise at least {MIN_HEARTBEAT_TIMEOUT_S} s")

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
        box = info.data.get("box")          # absent when the box itself was invalid
        if limits is not None and box is not None:
            limits.check_ratings(preset(box.preset))
        return limits

    def geometry(self) -> Geometry:
        """The geometry the controller's kinematics use: the preset's, calibrated if accepted."""
        nominal = preset(self.box.preset)
        if self.calibration is None:
            return nominal
        return nominal.with_initial_lengths(self.calibration.initial_lengths_m)

    def limit_settings(self) -> LimitSettings:
        """The limits in force: ``limits``, or the box preset's defaults."""
        return self.limits or LimitSettings.for_preset(self.box.preset)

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
