"""Limits and interlocks: actuator stroke and force, Cartesian displacement and
load, and the command increment per step.

Targets are checked before any motion (:meth:`Limits.check_target`); during
motion every tick's measurements are checked (:meth:`Limits.check_tick`). A
trip produces a :class:`LimitEvent` carrying its configured action.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, Geometry


class LimitAction(str, Enum):
    """What a trip does, in increasing severity."""

    INDICATE = "indicate"          # record the event, carry on
    HOLD = "hold"                  # freeze the command where it is, end the step
    STOP = "stop"                  # hold, and refuse new steps until reset
    HYDRAULICS_OFF = "hydraulics-off"  # hold, stop, and switch pressure off


class LimitKind(str, Enum):
    STROKE = "actuator-stroke"
    FORCE = "actuator-force"
    DISPLACEMENT = "cartesian-displacement"
    LOAD = "cartesian-load"
    INCREMENT = "command-increment"


@dataclass(frozen=True)
class LimitEvent:
    """One limit trip: what, where, by how much, and what was done."""

    kind: LimitKind
    channel: str            # actuator (X1..Z3) or DOF (x..rz) name
    value: float            # SI units
    limit: float
    action: LimitAction
    time_s: float
    before_motion: bool

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kind"], d["action"] = self.kind.value, self.action.value
        return d

    def describe(self) -> str:
        when = "target refused" if self.before_motion else f"tripped at t={self.time_s:.3f} s"
        return (f"{self.kind.value} limit on {self.channel}: {self.value:.9g} beyond "
                f"{self.limit:.9g} ({when}; action {self.action.value})")


class LimitViolation(RuntimeError):
    """A target refused before motion, or a trip that ended the step."""

    def __init__(self, events: list[LimitEvent]):
        self.events = events
        super().__init__("; ".join(e.describe() for e in events))


@dataclass
class Band:
    """Lower and upper bounds on six channels, with the action of a trip."""

    lower: np.ndarray
    upper: np.ndarray
    action: LimitAction = LimitAction.HOLD

    def __post_init__(self) -> None:
        self.lower = _six(self.lower, "lower")
        self.upper = _six(self.upper, "upper")
        if np.any(self.lower >= self.upper):
            raise ValueError("every lower limit must be below its upper limit")
        self.action = LimitAction(self.action)
        # Plain floats for the per-tick check.
        self.bounds = tuple(zip(self.lower.tolist(), self.upper.tolist()))

    @classmethod
    def symmetric(cls, half: object, action: LimitAction = LimitAction.HOLD) -> Band:
        half = _six(half, "half range")
        return cls(-half, half, action)

    def violations(self, values) -> list[tuple[int, float, float]]:
        """(channel, value, limit) for each value outside its band."""
        out = []
        for j, (v, (lo, hi)) in enumerate(zip(values, self.bounds)):
            if not lo <= v <= hi:          # NaN fails both comparisons: a trip
                out.append((j, float(v), hi if v > hi or math.isnan(v) else lo))
        return out


def _six(value, name: str) -> np.ndarray:
    out = np.array(value, dtype=float)
    if out.ndim == 0:
        out = np.full(6, float(out))
    if out.shape != (6,) or np.any(np.isnan(out)):
        raise ValueError(f"{name} must be one number or six numbers")
    return out


class Limits:
    """All limits of one box.

    Parameters
    ----------
    stroke, force : Band
        Actuator strokes (m) and forces (N).
    displacement, load : Band
        Cartesian pose at the control point (m, rad) and loads (N, N·m).
    increment_cartesian, increment_stroke : ndarray, shape (6,)
        Largest change of target from one step to the next (m, rad; m).
    increment_action : LimitAction
    """

    def __init__(self, stroke: Band, force: Band, displacement: Band, load: Band,
                 increment_cartesian, increment_stroke,
                 increment_action: LimitAction = LimitAction.HOLD):
        self.stroke, self.force, self.displacement, self.load = stroke, force, displacement, load
        self._bounds_key: tuple = ()
        self._bounds: tuple = ()
        self.increment_cartesian = _six(increment_cartesian, "increment_cartesian")
        self.increment_stroke = _six(increment_stroke, "increment_stroke")
        if np.any(self.increment_cartesian <= 0) or np.any(self.increment_stroke <= 0):
            raise ValueError("increment limits must be positive")
        self.increment_action = LimitAction(increment_action)
        self.events: list[LimitEvent] = []

    @property
    def _tick_bounds(self) -> tuple:
        """(lower, upper) of the 24 channels checked every tick, in check_tick order."""
        bands = (self.stroke, self.force, self.displacement, self.load)
        key = tuple(map(id, bands))
        if self._bounds_key != key:
            self._bounds_key = key
            self._bounds = tuple(b for band in bands for b in band.bounds)
        return self._bounds

    @classmethod
    def for_geometry(cls, geometry: Geometry, stroke_margin: float = 0.98) -> Limits:
        """Defaults from the box ratings: strokes and forces within the actuators',
        Cartesian bands wide enough not to bind before them, increments of
        10 mm / 2° / 10 mm of stroke per step."""
        strokes = geometry.stroke_limit_m * stroke_margin
        big = 5.0 * float(np.max(geometry.stroke_limit_m))
        load = 10.0 * float(np.max(geometry.force_capacity_n))
        return cls(stroke=Band.symmetric(strokes), force=Band.symmetric(geometry.force_capacity_n),
                   displacement=Band.symmetric([big] * 3 + [math.radians(20.0)] * 3),
                   load=Band.symmetric([load] * 6),
                   increment_cartesian=[0.010] * 3 + [math.radians(2.0)] * 3,
                   increment_stroke=[0.010] * 6)

    # ---- before motion -----------------------------------------------------------
    def check_path(self, poses, strokes, time_s: float = 0.0) -> None:
        """Refuse a continuous motion any of whose points is out of bounds (raises, records)."""
        for pose, stroke in zip(poses, strokes):
            self.check_target(pose, stroke, pose, stroke, time_s)

    def check_target(self, pose, strokes, previous_pose, previous_strokes, time_s: float = 0.0) -> None:
        """Refuse a step whose target or increment is out of bounds (raises, records)."""
        events = []
        for kind, band, values, names in (
                (LimitKind.STROKE, self.stroke, strokes, ACTUATOR_NAMES),
                (LimitKind.DISPLACEMENT, self.displacement, pose, DOF_NAMES)):
            for j, value, limit in band.violations(values):
                events.append(LimitEvent(kind, names[j], value, limit, band.action, time_s, True))
        for values, previous, bound, names in (
                (pose, previous_pose, self.increment_cartesian, DOF_NAMES),
                (strokes, previous_strokes, self.increment_stroke, ACTUATOR_NAMES)):
            for j, delta in enumerate(np.asarray(values) - np.asarray(previous)):
                if not abs(delta) <= bound[j]:
                    events.append(LimitEvent(LimitKind.INCREMENT, names[j], float(delta),
                                             float(math.copysign(bound[j], delta)),
                                             self.increment_action, time_s, True))
        if events:
            self.events.extend(events)
            raise LimitViolation(events)

    # ---- every tick ----------------------------------------------------------------
    def check_tick(self, strokes, forces, pose, loads, time_s: float) -> list[LimitEvent]:
        """Trips among this tick's measurements (recorded); empty when all is well."""
        values = [*strokes, *forces, *pose, *loads]
        # One pass over the 24 channels; NaN fails both comparisons: a trip.
        if all(lo <= v <= hi for v, (lo, hi) in zip(values, self._tick_bounds)):
            return []
        events = []
        for kind, band, first, names in (
                (LimitKind.STROKE, self.stroke, 0, ACTUATOR_NAMES),
                (LimitKind.FORCE, self.force, 6, ACTUATOR_NAMES),
                (LimitKind.DISPLACEMENT, self.displacement, 12, DOF_NAMES),
                (LimitKind.LOAD, self.load, 18, DOF_NAMES)):
            for j, value, limit in band.violations(values[first:first + 6]):
                events.append(LimitEvent(kind, names[j], value, limit, band.action, time_s, False))
        self.events.extend(events)
        return events
