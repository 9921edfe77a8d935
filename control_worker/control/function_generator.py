"""Function generator: periodic commands in actuator or Cartesian space.

target(t) = centre + amplitude·w(t) for t in [0, cycles / f], where w is a unit
waveform (sine, triangle, square, ramp, or a linear-chirp sweep from
``frequency_hz`` to ``end_frequency_hz``) and the centre is the present pose
or strokes plus ``offset`` (reached first by a ramp-hold step). Every waveform
starts at w(0) = 0 and the motion ends at the centre.

What a motion asks of each actuator (:meth:`FunctionGenerator.demand`): the
peak speed of its stroke along the smooth parts, and its largest step. A
square wave is a true step at each edge (and from the centre at the start), a
ramp (sawtooth) falls back from its peak to the centre in a step every period,
and a motion that does not end where w = 0 returns to the centre in a step: a
piston follows a step only as fast as its rated speed allows, so the runner
refuses such a motion unless its steps are within one tick at that speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Values of w on [−1, 1] at which a motion's strokes are evaluated for their
#: speed: the slope dl/dw by differences over 1/500 of the amplitude (a sine's
#: peak speed is then found within 1e-6 of 2πfA).
SPEED_POINTS = 1001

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


@dataclass(frozen=True)
class StrokeDemand:
    """What a function-generator motion asks of each actuator (SI units).

    ``speed_m_s``: peak stroke speed of the smooth parts; ``step_m``: the
    largest stroke step the waveform makes in no time; ``step_kind``: what that
    step is, "edge" (a square wave's), "flyback" (a ramp's, each period) or
    "end" (the return to the centre of a motion that does not end at w = 0),
    None without a step.
    """

    speed_m_s: tuple[float, ...]
    step_m: tuple[float, ...]
    step_kind: tuple[str | None, ...]


def _rate(settings: FunctionSettings, w: np.ndarray) -> tuple[float, np.ndarray]:
    """(r, q(w)) with |dw/dt| ≤ r·q(w) wherever the waveform passes w smoothly."""
    f = settings.frequency_hz
    if settings.shape in ("sine", "sweep"):
        # w = sin(φ): |dw/dt| = φ'·√(1 − w²); a sweep's φ' is 2π times its frequency
        # of the moment, at most the larger end.
        fastest = max(f, settings.end_frequency_hz or f)
        return 2 * math.pi * fastest, np.sqrt(np.clip(1.0 - w * w, 0.0, 1.0))
    if settings.shape == "triangle":
        return 4.0 * f, np.ones_like(w)                  # 0 → 1 in a quarter period
    if settings.shape == "ramp":
        return f, (w >= 0.0).astype(float)               # 0 → 1 in a period
    return 0.0, np.zeros_like(w)                         # square: flat between its edges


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

    def demand(self, strokes_of: Callable[[np.ndarray], np.ndarray], scale: float = 1.0,
               points: int = SPEED_POINTS) -> StrokeDemand:
        """Peak stroke speeds and steps of the motion, its amplitude times ``scale``.

        ``strokes_of`` maps targets, shape (n, 6), to strokes (n, 6): the
        kinematics' ``inverse_many`` in Cartesian space, the identity in actuator
        space. Every target is centre + amplitude·w, so stroke_j(t) = g_j(w(t))
        and its speed is |g_j'(w)|·|dw/dt|: g_j' by differences over ``points``
        values of w on [−1, 1], |dw/dt| from the waveform (sine 2πf√(1 − w²),
        a sweep's at its faster end, triangle 4f, ramp f). The steps: a square
        wave's 0 → 1 at the start and ±1 → ∓1 at its edges, a ramp's 1 → 0 each
        period, and w at the end → 0 (the return to the centre).
        """
        s = self.settings
        amplitude = np.asarray(s.amplitude, dtype=float) * scale
        centre = np.asarray(self.centre, dtype=float)
        w = np.linspace(-1.0, 1.0, points)
        strokes = np.asarray(strokes_of(centre + np.outer(w, amplitude)), dtype=float)
        slopes = np.abs(np.diff(strokes, axis=0)) / np.diff(w)[:, None]
        rate, weight = _rate(s, 0.5 * (w[1:] + w[:-1]))
        speed = rate * np.max(slopes * weight[:, None], axis=0)
        w_end = waveform(s, s.duration_s * (1.0 - 1e-12))          # its last value
        steps = [("end", w_end, 0.0)]
        if s.shape == "square":
            steps.append(("edge", 0.0, 1.0))
            if s.cycles > 0.5:
                steps.append(("edge", 1.0, -1.0))
            if s.cycles > 1.0:
                steps.append(("edge", -1.0, 1.0))
        if s.shape == "ramp" and s.cycles > 1.0:
            steps.append(("flyback", 1.0, 0.0))
        ends = np.array([[a, b] for _, a, b in steps]).ravel()
        at = np.asarray(strokes_of(centre + np.outer(ends, amplitude)), dtype=float).reshape(len(steps), 2, 6)
        sizes = np.abs(at[:, 1] - at[:, 0])
        largest = np.argmax(sizes, axis=0)
        return StrokeDemand(
            speed_m_s=tuple(speed.tolist()), step_m=tuple(sizes.max(axis=0).tolist()),
            step_kind=tuple(steps[k][0] if sizes[k, j] > 0 else None for j, k in enumerate(largest)))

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
