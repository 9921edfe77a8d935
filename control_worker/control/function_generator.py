"""Function generator: periodic commands in actuator or Cartesian space.

target(t) = centre + amplitude·w(t) for t in [0, cycles / f], where w is a unit
waveform (sine, triangle, square, ramp, or a linear-chirp sweep from
``frequency_hz`` to ``end_frequency_hz``) and the centre is the present pose
or strokes plus ``offset`` (reached first by a ramp-hold step). Every waveform
starts at w(0) = 0 and the motion ends at the centre; the runner's per-tick
increment cap still applies (a square wave's edges become 0.5 mm/tick slopes).
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

Six = tuple[float, float, float, float, float, float]


class FunctionSettings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    shape: Literal["sine", "triangle", "square", "ramp", "sweep"] = "sine"
    space: Literal["actuator", "cartesian"] = "cartesian"
    amplitude: Six = Field(description="per actuator (m) or DOF (m, rad)")
    frequency_hz: float = Field(gt=0, le=20)
    end_frequency_hz: float | None = Field(None, gt=0, le=20, description="sweep only")
    cycles: float = Field(1.0, gt=0, le=100_000)
    offset: Six = Field((0.0,) * 6, description="centre relative to the present position")

    @model_validator(mode="after")
    def _sweep_needs_end(self) -> FunctionSettings:
        if (self.shape == "sweep") != (self.end_frequency_hz is not None):
            raise ValueError("end_frequency_hz is required for a sweep and only for a sweep")
        return self

    @property
    def duration_s(self) -> float:
        if self.shape == "sweep":
            # cycles counted at the mean frequency of the linear chirp
            return self.cycles / (0.5 * (self.frequency_hz + self.end_frequency_hz))
        return self.cycles / self.frequency_hz


def waveform(settings: FunctionSettings, t: float) -> float:
    """Unit waveform w(t), w(0) = 0, |w| ≤ 1."""
    f = settings.frequency_hz
    if settings.shape == "sweep":
        rate = (settings.end_frequency_hz - f) / settings.duration_s
        return math.sin(2 * math.pi * (f * t + 0.5 * rate * t * t))
    phase = (f * t) % 1.0
    if settings.shape == "sine":
        return math.sin(2 * math.pi * phase)
    if settings.shape == "triangle":
        return 4 * phase if phase < 0.25 else 2 - 4 * phase if phase < 0.75 else 4 * phase - 4
    if settings.shape == "square":
        return 0.0 if t == 0 else (1.0 if phase < 0.5 else -1.0)
    return phase                                   # ramp (sawtooth) 0 → 1


class FunctionGenerator:
    """The target of the motion at any time.

    Parameters
    ----------
    settings : FunctionSettings
    centre : sequence of 6 floats
        Pose (Cartesian) or strokes (actuator) the motion is about.
    start_time_s : float
    """

    def __init__(self, settings: FunctionSettings, centre, start_time_s: float):
        self.settings = settings
        self.centre = [float(v) for v in centre]
        self.start_time_s = start_time_s

    def value(self, time_s: float) -> list[float]:
        """Target at ``time_s``; the centre once the motion is over."""
        t = time_s - self.start_time_s
        w = waveform(self.settings, t) if t < self.settings.duration_s else 0.0
        return [c + a * w for c, a in zip(self.centre, self.settings.amplitude)]

    def finished(self, time_s: float) -> bool:
        return time_s - self.start_time_s >= self.settings.duration_s

    def samples(self, per_cycle: int = 64, limit: int = 4000) -> list[list[float]]:
        """Targets along the whole motion, for checking limits before it starts."""
        s = self.settings
        count = min(limit, max(2, int(per_cycle * s.cycles)))
        return [self.value(self.start_time_s + s.duration_s * k / count) for k in range(count + 1)]
