"""Function generator: periodic commands in actuator or Cartesian space.

target(t) = centre + amplitude·w(t) for t in [0, cycles / f], where w is a unit
waveform (sine, triangle, square, ramp, or a linear-chirp sweep from
``frequency_hz`` to ``end_frequency_hz``) and the centre is the present pose
or strokes plus ``offset`` (reached first by a ramp-hold step). Every waveform
starts at w(0) = 0 and the motion ends at the centre; the runner's per-tick
command cap still applies (a square wave's edges become slopes at the
actuators' rated speed).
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

    def envelope(self, points_per_period: int = 200) -> list[list[float]]:
        """Points that bound the whole motion, for checking limits before it starts.

        Every target is centre + amplitude·w with one scalar |w| ≤ 1, so the
        motion stays inside the box centre ± |amplitude| per axis: its corners
        (each axis at either end, 2^n for n axes that move), then one period
        sampled densely (``points_per_period``), which holds every value w
        takes whatever the number of cycles (a sweep's chirp only changes how
        fast w runs through them), for limits that are not convex in the pose.
        """
        moving = [j for j, a in enumerate(self.settings.amplitude) if a != 0.0]
        corners = []
        for k in range(2 ** len(moving)):
            point = list(self.centre)
            for bit, j in enumerate(moving):
                sign = 1.0 if k >> bit & 1 else -1.0
                point[j] += sign * abs(self.settings.amplitude[j])
            corners.append(point)
        s = self.settings
        if s.shape == "sweep":
            unit = [math.sin(2 * math.pi * k / points_per_period) for k in range(points_per_period)]
        else:
            unit = [waveform(s, k / (points_per_period * s.frequency_hz)) for k in range(points_per_period)]
        period = [[c + a * w for c, a in zip(self.centre, s.amplitude)] for w in unit]
        return corners + period
