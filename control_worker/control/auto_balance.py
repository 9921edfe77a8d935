"""Auto-balance for a safe start (report §5.4.1, Fig. 5.16).

Before pressure is applied, each actuator's command is adjusted until its
servo error (command − feedback, as the analog controller sees it) sits at
its balanced value: the constant error the loop settles to under pressure when
the valve spool is at its null. Applying pressure then moves nothing, wherever
the platform happened to rest. One :class:`AutoBalance` is a tick object:

    command ← command + g·(e_balanced − e_measured)      every tick

and it is balanced when every |e_balanced − e_measured|, averaged over the
last ``settle_ticks`` ticks, is within ``window_m``.
"""

from __future__ import annotations

import operator

from pydantic import BaseModel, ConfigDict, Field

from control_worker.control.faults import StepFault

Six = tuple[float, float, float, float, float, float]


class AutoBalanceSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    gain: float = Field(0.02, gt=0, le=0.5,
                        description="fraction of the error corrected per tick (original 0.005-0.05)")
    balanced_servo_error_m: Six = Field(
        (0.0,) * 6, description="servo error of each actuator at valve null (from valve balancing)")
    window_m: float = Field(2e-6, gt=0, description="accepted |balanced − measured| (averaged)")
    settle_ticks: int = Field(200, ge=1, description="ticks averaged for the window test")
    timeout_s: float = Field(20.0, gt=0)


class AutoBalanceTimeout(StepFault):
    """The servo errors did not settle; pressure stays refused."""


class AutoBalance:
    """The auto-balance feedback loop of one box (Fig. 5.16).

    Parameters
    ----------
    command : sequence of 6 floats
        The present actuator commands, m.
    settings : AutoBalanceSettings
    """

    def __init__(self, command, settings: AutoBalanceSettings):
        self.settings = settings
        self.command = [float(c) for c in command]
        self.balanced = False
        self._sum = [0.0] * 6
        self._count = 0

    def update(self, servo_errors) -> list[float]:
        """One tick: measured servo errors (m) in, new commands (m) out."""
        s = self.settings
        miss = list(map(operator.sub, s.balanced_servo_error_m, servo_errors))
        self.command = [c + s.gain * m for c, m in zip(self.command, miss)]
        self._sum = list(map(operator.add, self._sum, miss))
        self._count += 1
        if self._count == s.settle_ticks:
            self.balanced = all(abs(v) / s.settle_ticks <= s.window_m for v in self._sum)
            self._sum, self._count = [0.0] * 6, 0
        return self.command
