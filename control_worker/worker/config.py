"""The worker's configuration: one validated document (JSON file or the embedded default)."""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from control_worker.control.auto_balance import AutoBalanceSettings
from control_worker.control.mixed_mode import MixedModeSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.simulation.config import SimulatedBoxConfig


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
    heartbeat_timeout_s: float = Field(
        2.0, ge=0, description="no backend heartbeat for this long: hold (0 disables the watchdog)")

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
