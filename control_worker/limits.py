"""Limits and interlocks: actuator stroke and force, Cartesian displacement and
load, the command increment per step, the commands written, the following
error, and the sensors themselves.

Targets are checked before any motion (:meth:`Limits.check_target`). Every
tick, the actuator-space checks (:meth:`Limits.check_actuators`: bands,
readings that are not numbers, frozen channels, following error) run before
the kinematics, the Cartesian ones after (:meth:`Limits.check_cartesian`),
and the commands are checked before they are written
(:meth:`Limits.check_commands`). A trip produces a :class:`LimitEvent`
carrying its configured action.

Trips are latched, as an MTS limit detector's are: a quantity out of band
produces one event, then none while it stays latched, until :meth:`reset`.
A latched band channel is widened to where the reading tripped (plus a margin
of :data:`BACKOFF_MARGIN` of the half range), so holding there trips nothing;
the widening stays after the reset until the reading is back inside its band.
Motion after a reset may therefore only reduce each still-violated quantity:
a reading beyond the widened bound trips, and a target must lie strictly
inward of the tripping value itself (the margin is for the readings' noise,
not for motion further out). An ``indicate`` trip latches only while its
reading stays out of band.

The latched trips and widened bounds survive a restart of the worker through
:meth:`Limits.latched_state` and :meth:`Limits.restore_latched`;
:attr:`Limits.generation` changes whenever they do.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from enum import Enum

import numpy as np

from control_worker.control.faults import StepFault
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, Geometry

# Margin of a latched channel's widened bound beyond the tripping reading, as a
# fraction of the band's half range: 44 N on a 4448 N actuator (22 σ of the
# load cells), 0.5 mm on a 50.8 mm stroke.
BACKOFF_MARGIN = 0.01

# Rated piston speed of each preset's actuators, m/s: the speed of the valve
# fully open (the simulated valves' ``max_speed_m_s``). A custom box says its own.
RATED_SPEED_M_S = {
    "fifth-scale-left": 0.05, "fifth-scale-right": 0.05,
    "full-scale-left": 0.05, "full-scale-right": 0.05,
}


class LimitAction(str, Enum):
    """What a trip does, in increasing severity."""

    INDICATE = "indicate"          # record the event, carry on
    HOLD = "hold"                  # hold position, end the step, refuse motion until reset
    STOP = "stop"                  # hold, and the controller is stopped until reset
    HYDRAULICS_OFF = "hydraulics-off"  # hold, stop, and switch pressure off


class LimitKind(str, Enum):
    """What tripped. The values travel in events; new kinds are appended."""

    STROKE = "actuator-stroke"
    FORCE = "actuator-force"
    DISPLACEMENT = "cartesian-displacement"
    LOAD = "cartesian-load"
    INCREMENT = "command-increment"
    FOLLOWING_ERROR = "following-error"    # |command − stroke| too large for too long
    SENSOR = "sensor"                      # a reading not a number, or frozen
    KINEMATICS = "kinematics"              # no pose for the strokes read
    COMMAND = "actuator-command"           # a command beyond the stroke band (clamped)


@dataclass(frozen=True)
class LimitEvent:
    """One limit trip: what, where, by how much, and what was done."""

    kind: LimitKind
    channel: str            # actuator (X1..Z3) or DOF (x..rz) name; "X1 stroke", "X1 force" for sensors
    value: float            # SI units
    limit: float
    action: LimitAction
    time_s: float
    before_motion: bool

    def to_dict(self) -> dict:
        d = asdict(self)
        d["kind"], d["action"] = self.kind.value, self.action.value
        return d

    @classmethod
    def from_dict(cls, d: dict) -> LimitEvent:
        """The event :meth:`to_dict` made (numbers may also be the texts "NaN",
        "Infinity", "-Infinity" of :meth:`Limits.latched_state`). Raises
        ValueError on a missing or unknown field, kind or action."""
        if not isinstance(d, dict):
            raise ValueError(f"a limit event must be a dict, got {type(d).__name__}")
        fields = ("kind", "channel", "value", "limit", "action", "time_s", "before_motion")
        if set(d) != set(fields):
            raise ValueError(f"a limit event has the fields {', '.join(fields)}; got {', '.join(sorted(d))}")
        if not isinstance(d["channel"], str) or not isinstance(d["before_motion"], bool):
            raise ValueError("a limit event's channel is a text and before_motion a bool")
        time_s = _number(d["time_s"], "time_s")
        if not math.isfinite(time_s):
            raise ValueError("a limit event's time_s must be finite")
        return cls(LimitKind(d["kind"]), d["channel"], _number(d["value"], "value"),
                   _number(d["limit"], "limit"), LimitAction(d["action"]), time_s, d["before_motion"])

    def describe(self) -> str:
        when = "target refused" if self.before_motion else f"tripped at t={self.time_s:.3f} s"
        return (f"{self.kind.value} limit on {self.channel}: {self.value:.9g} beyond "
                f"{self.limit:.9g} ({when}; action {self.action.value})")


class LimitViolation(StepFault):
    """A target refused before motion, or a trip that ended the step."""

    def __init__(self, events: list[LimitEvent]):
        self.events = events
        super().__init__("; ".join(e.describe() for e in events))


@dataclass(frozen=True, eq=False)
class Band:
    """Lower and upper bounds on six channels, with the action of a trip.

    Fixed once made: the bounds are copied into read-only arrays and the fields
    cannot be reassigned, so the per-tick bounds :class:`Limits` derives from a
    band never go stale. A new band is a new :class:`Band`, set on the limits.
    """

    lower: np.ndarray
    upper: np.ndarray
    action: LimitAction = LimitAction.HOLD

    def __post_init__(self) -> None:
        lower, upper = _six(self.lower, "lower"), _six(self.upper, "upper")
        if np.any(lower >= upper):
            raise ValueError("every lower limit must be below its upper limit")
        lower.flags.writeable = upper.flags.writeable = False
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "action", LimitAction(self.action))
        # Plain floats for the per-tick check.
        object.__setattr__(self, "bounds", tuple(zip(lower.tolist(), upper.tolist())))

    @classmethod
    def symmetric(cls, half: object, action: LimitAction = LimitAction.HOLD) -> Band:
        half = _six(half, "half range")
        return cls(-half, half, action)

    def violations(self, values) -> list[tuple[int, float, float]]:
        """(channel, value, limit) for each value outside its band."""
        return _outside(self.bounds, values)


def _outside(bounds, values) -> list[tuple[int, float, float]]:
    """(channel, value, bound) for each value outside its (lower, upper)."""
    out = []
    for j, (v, (lo, hi)) in enumerate(zip(values, bounds)):
        if not lo <= v <= hi:          # NaN fails both comparisons: a trip
            out.append((j, float(v), hi if v > hi or math.isnan(v) else lo))
    return out


_NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _number(value, name: str) -> float:
    """A float from JSON: a number, or one of the texts :func:`_json_number` writes."""
    if isinstance(value, str) and value in _NON_FINITE:
        return _NON_FINITE[value]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    return float(value)


def _json_number(value: float):
    """A float as strict JSON: non-finite ones as text (JSON has no NaN)."""
    if math.isfinite(value):
        return value
    return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")


def _band(band, name: str) -> Band:
    if not isinstance(band, Band):
        raise TypeError(f"{name} must be a Band, got {type(band).__name__}")
    return band


def _six(value, name: str) -> np.ndarray:
    out = np.array(value, dtype=float)
    if out.ndim == 0:
        out = np.full(6, float(out))
    if out.shape != (6,) or not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be one finite number or six")
    return out


def _positive_six(value, name: str) -> list[float]:
    out = _six(value, name)
    if np.any(out <= 0):
        raise ValueError(f"{name} must be positive")
    return out.tolist()


def _duration(value, name: str) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{name} must be a finite time ≥ 0 s")
    return value


# The four bands checked every tick, in check order: kind, attribute, channel names.
_BANDS = ((LimitKind.STROKE, "stroke", ACTUATOR_NAMES), (LimitKind.FORCE, "force", ACTUATOR_NAMES),
          (LimitKind.DISPLACEMENT, "displacement", DOF_NAMES), (LimitKind.LOAD, "load", DOF_NAMES))
_NO_TIMERS = [None] * 6       # no following-error timer running
_SENSOR_NAMES = tuple(f"{a} stroke" for a in ACTUATOR_NAMES) + tuple(f"{a} force" for a in ACTUATOR_NAMES)
# The channels an event of each kind may name (a restored state is checked against them).
_CHANNELS = {LimitKind.STROKE: ACTUATOR_NAMES, LimitKind.FORCE: ACTUATOR_NAMES,
             LimitKind.DISPLACEMENT: DOF_NAMES, LimitKind.LOAD: DOF_NAMES,
             LimitKind.INCREMENT: ACTUATOR_NAMES + DOF_NAMES, LimitKind.FOLLOWING_ERROR: ACTUATOR_NAMES,
             LimitKind.SENSOR: _SENSOR_NAMES, LimitKind.KINEMATICS: ("pose",),
             LimitKind.COMMAND: ACTUATOR_NAMES}


class Limits:
    """All limits of one box, and the latched trips.

    Parameters
    ----------
    stroke, force : Band
        Actuator strokes (m) and forces (N). The stroke band also bounds the
        commands written.
    displacement, load : Band
        Cartesian pose at the control point (m, rad) and loads (N, N·m).
    increment_cartesian, increment_stroke : ndarray, shape (6,)
        Largest change of target from one step to the next (m, rad; m).
    increment_action : LimitAction
    following_error_m : float or six floats
        Largest |command − measured stroke| per actuator, m ...
    following_error_time_s : float
        ... for longer than this, s: then a ``following-error`` trip.
    following_error_action : LimitAction
    frozen_channel_s : float
        A stroke or force reading bit-identical for longer than this (s) is a
        dead channel: a ``sensor`` trip. 0 turns the check off (for noiseless
        simulations); with real sensors noise makes every reading differ.
    sensor_action : LimitAction
        Action of a reading that is not a number, a frozen channel or a pose
        the kinematics cannot find; never ``indicate`` (no pose, no tick).
    rated_speed_m_s : float or six floats
        Rated piston speed, m/s: the command may not change faster.
    max_events : int
        Events kept in :attr:`events` (the oldest go; :attr:`dropped_events` counts them).

    Attributes
    ----------
    generation : int
        Incremented whenever the latched trips or the widened bounds change (a
        latch, an unlatch, a reset, a widening dropped, a restore): a caller
        that saves :meth:`latched_state` compares it each tick.
    """

    def __init__(self, stroke: Band, force: Band, displacement: Band, load: Band,
                 increment_cartesian, increment_stroke,
                 increment_action: LimitAction = LimitAction.HOLD, *,
                 following_error_m=2e-3, following_error_time_s: float = 0.5,
                 following_error_action: LimitAction = LimitAction.HOLD,
                 frozen_channel_s: float = 0.0, sensor_action: LimitAction = LimitAction.HOLD,
                 rated_speed_m_s=0.05, max_events: int = 1000):
        # Per widened band channel: (the reading that tripped it, the bound beyond the band).
        self._widened: dict[tuple[LimitKind, int], tuple[float, float]] = {}
        self.generation = 0     # counts the changes of the latched trips and widened bounds
        for (_, attribute, _), band in zip(_BANDS, (stroke, force, displacement, load)):
            setattr(self, "_" + attribute, _band(band, attribute))
        self._refresh()
        self.increment_cartesian = _six(increment_cartesian, "increment_cartesian")
        self.increment_stroke = _six(increment_stroke, "increment_stroke")
        if np.any(self.increment_cartesian <= 0) or np.any(self.increment_stroke <= 0):
            raise ValueError("increment limits must be positive")
        self.increment_action = LimitAction(increment_action)
        self.following_error_m = _positive_six(following_error_m, "following_error_m")
        self.following_error_time_s = _duration(following_error_time_s, "following_error_time_s")
        self.following_error_action = LimitAction(following_error_action)
        self.frozen_channel_s = _duration(frozen_channel_s, "frozen_channel_s")
        self.sensor_action = LimitAction(sensor_action)
        if self.sensor_action is LimitAction.INDICATE:
            raise ValueError("sensor_action cannot be indicate: without a reading there is no tick")
        self._rated_speed_m_s = tuple(_positive_six(rated_speed_m_s, "rated_speed_m_s"))
        if not (isinstance(max_events, int) and max_events >= 1):
            raise ValueError("max_events must be a positive integer")
        self.events: deque[LimitEvent] = deque(maxlen=max_events)
        self.dropped_events = 0
        self._latched: dict[tuple[LimitKind, str], LimitEvent] = {}
        self._following_since: list[float | None] = [None] * 6
        self._last_readings: list[float] = []
        self._changed_s: list[float] = []

    @classmethod
    def for_geometry(cls, geometry: Geometry, stroke_margin: float = 0.98) -> Limits:
        """Defaults from the box ratings: strokes and forces within the actuators',
        Cartesian bands wide enough not to bind before them, increments of
        10 mm / 2° / 10 mm of stroke per step, the preset's rated speed."""
        strokes = geometry.stroke_limit_m * stroke_margin
        big = 5.0 * float(np.max(geometry.stroke_limit_m))
        load = 10.0 * float(np.max(geometry.force_capacity_n))
        return cls(stroke=Band.symmetric(strokes), force=Band.symmetric(geometry.force_capacity_n),
                   displacement=Band.symmetric([big] * 3 + [math.radians(20.0)] * 3),
                   load=Band.symmetric([load] * 6),
                   increment_cartesian=[0.010] * 3 + [math.radians(2.0)] * 3,
                   increment_stroke=[0.010] * 6,
                   rated_speed_m_s=RATED_SPEED_M_S.get(geometry.name, 0.05))

    @property
    def rated_speed_m_s(self) -> tuple[float, ...]:
        """Rated piston speed per actuator, m/s. Fixed: a runner derives its
        per-tick command cap from it when it adopts these limits."""
        return self._rated_speed_m_s

    # ---- bands, and the bounds in force now ---------------------------------------------
    stroke = property(lambda self: self._stroke, lambda self, band: self._set_band("_stroke", band))
    force = property(lambda self: self._force, lambda self, band: self._set_band("_force", band))
    displacement = property(lambda self: self._displacement,
                            lambda self, band: self._set_band("_displacement", band))
    load = property(lambda self: self._load, lambda self, band: self._set_band("_load", band))

    def _set_band(self, attribute: str, band: Band) -> None:
        setattr(self, attribute, _band(band, attribute[1:]))
        self._refresh()

    def _refresh(self) -> None:
        """Recompute the bounds in force: those checked every tick (the bands,
        latched channels widened by the margin) and those of the targets (a
        widened channel's target strictly inward of its tripping value)."""
        bounds, targets = [], []
        for kind, attribute, _ in _BANDS:
            for j, (lo, hi) in enumerate(getattr(self, attribute).bounds):
                target = ((lo, hi), (lo, hi))     # closed bounds, and the limits reported
                widened = self._widened.get((kind, j))
                if widened is not None:
                    tripped, wide = widened
                    if wide > tripped:            # tripped above the band
                        inward = max(hi, math.nextafter(tripped, -math.inf))
                        target = ((lo, inward), (lo, max(hi, tripped)))
                        hi = max(hi, wide)
                    else:
                        inward = min(lo, math.nextafter(tripped, math.inf))
                        target = ((inward, hi), (min(lo, tripped), hi))
                        lo = min(lo, wide)
                bounds.append((lo, hi))
                targets.append(target)
        self._stroke_bounds = tuple(bounds[:6])
        self._actuator_bounds = tuple(bounds[:12])
        self._pose_bounds = tuple(bounds[12:18])
        self._cartesian_bounds = tuple(bounds[12:])
        self._stroke_targets = tuple(targets[:6])
        self._pose_targets = tuple(targets[12:18])

    @property
    def active(self) -> list[LimitEvent]:
        """Every latched trip, indicate included (an indicate unlatches once back in band)."""
        return list(self._latched.values())

    @property
    def latched(self) -> list[LimitEvent]:
        """The trips that hold the box until :meth:`reset` (every action but indicate)."""
        return [e for e in self._latched.values() if e.action is not LimitAction.INDICATE]

    def reset(self) -> None:
        """The operator has dealt with the trips: unlatch them. A channel still
        out of band keeps its widened bound until it is back inside."""
        if self._latched:
            self._latched.clear()
            self.generation += 1
        self._following_since = [None] * 6
        self._last_readings = []

    # ---- saved and restored (a worker restart) --------------------------------------------
    def latched_state(self) -> dict:
        """The latched trips and widened bounds, as strict JSON (non-finite numbers
        as the texts "NaN", "Infinity", "-Infinity"): ``events``, each
        :meth:`LimitEvent.to_dict`, and ``widened``, each band channel's kind,
        channel, tripping value and widened bound. :meth:`restore_latched` takes it."""
        events = [{k: _json_number(v) if isinstance(v, float) else v for k, v in e.to_dict().items()}
                  for e in self._latched.values()]
        widened = []
        for (kind, j), (tripped, bound) in self._widened.items():
            names = next(n for k, _, n in _BANDS if k is kind)
            widened.append({"kind": kind.value, "channel": names[j], "tripped": tripped, "bound": bound})
        return {"events": events, "widened": widened}

    def restore_latched(self, state: dict) -> None:
        """Latch again the trips and widened bounds of :meth:`latched_state`
        (another :class:`Limits` of the same settings, e.g. before a worker
        restart): motion is refused until :meth:`reset`, and the widened bounds
        are in force until the readings are back in band. The events are not
        recorded again in :attr:`events`. What is latched or widened here already
        stays as it is. The whole state is checked first: a ValueError (a field
        missing or unknown, a channel the kind does not have, a widened bound
        not beyond its tripping value) changes nothing. A widening whose
        tripping value is inside this band is not restored: the band is stricter."""
        if not isinstance(state, dict) or not {"events", "widened"} <= set(state):
            raise ValueError("a latched state is a dict with 'events' and 'widened'")
        if not isinstance(state["events"], list) or not isinstance(state["widened"], list):
            raise ValueError("a latched state's 'events' and 'widened' must be lists")
        events = [LimitEvent.from_dict(d) for d in state["events"]]
        for event in events:
            if event.channel not in _CHANNELS[event.kind]:
                raise ValueError(f"a latched {event.kind.value} trip on an unknown channel {event.channel!r}")
        widened = {}
        for d in state["widened"]:
            if not isinstance(d, dict) or set(d) != {"kind", "channel", "tripped", "bound"}:
                raise ValueError("a widened bound has the fields kind, channel, tripped, bound")
            kind = LimitKind(d["kind"])
            band = next(((a, n) for k, a, n in _BANDS if k is kind), None)
            if band is None:
                raise ValueError(f"{kind.value} has no band to widen")
            attribute, names = band
            if d["channel"] not in names:
                raise ValueError(f"a widened {kind.value} bound on an unknown channel {d['channel']!r}")
            j = names.index(d["channel"])
            tripped, bound = _number(d["tripped"], "tripped"), _number(d["bound"], "bound")
            if not (math.isfinite(tripped) and math.isfinite(bound)) or tripped == bound:
                raise ValueError(f"the widened {kind.value} bound of {names[j]} must be finite and "
                                 "beyond its tripping value")
            lo, hi = getattr(self, attribute).bounds[j]
            if bound > tripped > hi or bound < tripped < lo:
                widened[(kind, j)] = (tripped, bound)
            elif not lo <= tripped <= hi:
                raise ValueError(f"the widened {kind.value} bound of {names[j]} ({bound!r}) is not "
                                 f"beyond its tripping value ({tripped!r}) on the side it tripped")
        changed = False
        for event in events:
            if self._latched.setdefault((event.kind, event.channel), event) is event:
                changed = True
        for key, value in widened.items():
            if self._widened.setdefault(key, value) is value:
                changed = True
        if changed:
            self.generation += 1
            self._refresh()

    def _record(self, events: list[LimitEvent]) -> None:
        self.dropped_events += max(0, len(self.events) + len(events) - self.events.maxlen)
        self.events.extend(events)

    def _latch(self, candidates: list[LimitEvent], kinds: tuple) -> list[LimitEvent]:
        """Record and latch what is not latched yet; unlatch the indicate trips of
        ``kinds`` that are no longer among the candidates. Returns the new events."""
        present = {(e.kind, e.channel) for e in candidates}
        for key in [k for k, e in self._latched.items()
                    if k[0] in kinds and e.action is LimitAction.INDICATE and k not in present]:
            del self._latched[key]
            self.generation += 1
        new = [e for e in candidates if (e.kind, e.channel) not in self._latched]
        for event in new:
            self._latched[(event.kind, event.channel)] = event
            if event.action is not LimitAction.INDICATE and math.isfinite(event.value):
                self._widen(event)
        if new:
            self.generation += 1
            self._record(new)
        return new

    def _widen(self, event: LimitEvent) -> None:
        """Widen a band channel to the reading that tripped it, plus the back-off
        margin; the tripping value is kept, as the bound of the targets."""
        for kind, attribute, names in _BANDS:
            if kind is event.kind:
                j = names.index(event.channel)
                lo, hi = getattr(self, attribute).bounds[j]
                margin = BACKOFF_MARGIN * 0.5 * (hi - lo)
                self._widened[(kind, j)] = (event.value,
                                            event.value + (margin if event.value > hi else -margin))
                self._refresh()
                return

    def _narrow(self, kind: LimitKind, values) -> None:
        """Drop the widening of each unlatched channel of ``kind`` whose reading is
        back in its band (a latched one keeps it: the box holds where it tripped)."""
        attribute, names = next((a, n) for k, a, n in _BANDS if k is kind)
        bounds = getattr(self, attribute).bounds
        for key in [k for k in self._widened if k[0] is kind and (kind, names[k[1]]) not in self._latched]:
            lo, hi = bounds[key[1]]
            if lo <= values[key[1]] <= hi:
                del self._widened[key]
                self.generation += 1
                self._refresh()

    # ---- pure ----------------------------------------------------------------------------
    def violations(self, strokes, forces, pose, loads) -> list[LimitEvent]:
        """Every band the given state is outside of (time 0, before motion).

        Pure: records nothing, latches nothing, ignores widened bounds.
        """
        events = []
        for (kind, attribute, names), values in zip(_BANDS, (strokes, forces, pose, loads)):
            band = getattr(self, attribute)
            for j, value, limit in band.violations(values):
                events.append(LimitEvent(kind, names[j], value, limit, band.action, 0.0, True))
        return events

    # ---- before motion -----------------------------------------------------------------
    def check_path(self, poses, strokes, time_s: float = 0.0) -> None:
        """Refuse a continuous motion any of whose points is out of bounds (raises, records)."""
        for pose, stroke in zip(poses, strokes):
            self.check_target(pose, stroke, pose, stroke, time_s)

    def check_target(self, pose, strokes, previous_pose, previous_strokes, time_s: float = 0.0) -> None:
        """Refuse a step whose target or increment is out of bounds (raises, records).

        A widened channel's bound is the value that tripped it, exclusive: a
        target may back off part of the way, never stay there or go further out
        (the margin beyond it is for the readings only).
        """
        events = (self._band_events(LimitKind.STROKE, self.stroke.action, strokes, time_s)
                  + self._band_events(LimitKind.DISPLACEMENT, self.displacement.action, pose, time_s))
        for values, previous, bound, names in (
                (pose, previous_pose, self.increment_cartesian, DOF_NAMES),
                (strokes, previous_strokes, self.increment_stroke, ACTUATOR_NAMES)):
            for j, delta in enumerate(np.asarray(values) - np.asarray(previous)):
                if not abs(delta) <= bound[j]:
                    events.append(LimitEvent(LimitKind.INCREMENT, names[j], float(delta),
                                             float(math.copysign(bound[j], delta)),
                                             self.increment_action, time_s, True))
        self._refuse(events)

    def _band_events(self, kind: LimitKind, action: LimitAction, values, time_s: float) -> list[LimitEvent]:
        names = ACTUATOR_NAMES if kind is LimitKind.STROKE else DOF_NAMES
        targets = self._stroke_targets if kind is LimitKind.STROKE else self._pose_targets
        events = []
        for j, value, limit in _outside([closed for closed, _ in targets], values):
            (lo, _), (reported_lo, reported_hi) = targets[j]
            events.append(LimitEvent(kind, names[j], value, reported_lo if limit == lo else reported_hi,
                                     action, time_s, True))
        return events

    def _refuse(self, events: list[LimitEvent]) -> None:
        if events:
            self._record(events)
            raise LimitViolation(events)

    # ---- every tick ----------------------------------------------------------------------
    def check_actuators(self, strokes, forces, servo_errors, time_s: float) -> list[LimitEvent]:
        """This tick's new trips in actuator space, before any kinematics.

        Stroke and force bands, readings that are not finite numbers, frozen
        channels (if ``frozen_channel_s`` > 0), and the following error
        |command − stroke| (``servo_errors``, m; None skips it and restarts its timers).
        """
        readings = [*strokes, *forces]
        bounds = self._actuator_bounds
        candidates = []
        if not all(lo <= v <= hi for v, (lo, hi) in zip(readings, bounds)):
            for j, value, limit in _outside(bounds, readings):
                if not math.isfinite(value):
                    candidates.append(LimitEvent(LimitKind.SENSOR, _SENSOR_NAMES[j], value, math.inf,
                                                 self.sensor_action, time_s, False))
                else:
                    kind, band, names = ((LimitKind.STROKE, self.stroke, ACTUATOR_NAMES) if j < 6
                                         else (LimitKind.FORCE, self.force, ACTUATOR_NAMES))
                    candidates.append(LimitEvent(kind, names[j % 6], value, limit, band.action,
                                                 time_s, False))
        if self.frozen_channel_s > 0:
            candidates += self._frozen(readings, time_s)
        if servo_errors is not None:
            candidates += self._following(servo_errors, time_s)
        elif any(t is not None for t in self._following_since):
            self._following_since = [None] * 6      # not checked: a new start when it is again
        if self._widened:
            self._narrow(LimitKind.STROKE, strokes)
            self._narrow(LimitKind.FORCE, forces)
        if not candidates and not self._latched:
            return []
        return self._latch(candidates, (LimitKind.STROKE, LimitKind.FORCE, LimitKind.SENSOR,
                                        LimitKind.FOLLOWING_ERROR))

    def _frozen(self, readings: list[float], time_s: float) -> list[LimitEvent]:
        """Channels whose reading has not changed by one bit for longer than frozen_channel_s."""
        if len(self._last_readings) != len(readings):
            self._last_readings, self._changed_s = list(readings), [time_s] * len(readings)
            return []
        events = []
        for k, (value, last) in enumerate(zip(readings, self._last_readings)):
            if value != last:
                self._changed_s[k] = time_s
            elif time_s - self._changed_s[k] > self.frozen_channel_s:
                events.append(LimitEvent(LimitKind.SENSOR, _SENSOR_NAMES[k], value, self.frozen_channel_s,
                                         self.sensor_action, time_s, False))
        self._last_readings = list(readings)
        return events

    def _following(self, servo_errors, time_s: float) -> list[LimitEvent]:
        """Actuators whose |command − stroke| has exceeded its bound for longer than the setting.

        A stroke that is not a number, or whose sensor trip is latched, has no
        following error of its own: the sensor trip already holds the box.
        """
        since = self._following_since
        # The usual tick: every error within its bound and no timer running (NaN fails the test).
        if since == _NO_TIMERS and all(-b <= e <= b for e, b in zip(servo_errors, self.following_error_m)):
            return []
        events = []
        for j, (error, bound) in enumerate(zip(servo_errors, self.following_error_m)):
            if not math.isfinite(error) or (LimitKind.SENSOR, _SENSOR_NAMES[j]) in self._latched:
                since[j] = None
            elif abs(error) > bound:
                if since[j] is None:
                    since[j] = time_s
                elif time_s - since[j] >= self.following_error_time_s:
                    events.append(LimitEvent(LimitKind.FOLLOWING_ERROR, ACTUATOR_NAMES[j], float(error),
                                             math.copysign(bound, error), self.following_error_action,
                                             time_s, False))
            else:
                since[j] = None
        return events

    def check_cartesian(self, pose, loads, time_s: float) -> list[LimitEvent]:
        """This tick's new trips of the Cartesian pose (m, rad) and loads (N, N·m)."""
        values = [*pose, *loads]
        bounds = self._cartesian_bounds
        candidates = []
        if not all(lo <= v <= hi for v, (lo, hi) in zip(values, bounds)):
            for j, value, limit in _outside(bounds, values):
                kind, band, names = ((LimitKind.DISPLACEMENT, self.displacement, DOF_NAMES) if j < 6
                                     else (LimitKind.LOAD, self.load, DOF_NAMES))
                candidates.append(LimitEvent(kind, names[j % 6], value, limit, band.action, time_s, False))
        if self._widened:
            self._narrow(LimitKind.DISPLACEMENT, pose)
            self._narrow(LimitKind.LOAD, loads)
        if not candidates and not self._latched:
            return []
        return self._latch(candidates, (LimitKind.DISPLACEMENT, LimitKind.LOAD))

    def check_commands(self, commands, time_s: float) -> tuple[list[float], list[LimitEvent]]:
        """Commands (m) clamped into the stroke band (widened where latched), and the new trips."""
        bounds = self._stroke_bounds
        if all(lo <= c <= hi for c, (lo, hi) in zip(commands, bounds)):
            if self._latched:
                self._latch([], (LimitKind.COMMAND,))
            return commands, []
        clamped, candidates = list(commands), []
        for j, value, limit in _outside(bounds, commands):
            clamped[j] = limit
            # A command that is not a number always holds: there is nothing to clamp it to.
            action = self.stroke.action if math.isfinite(value) else self.sensor_action
            candidates.append(LimitEvent(LimitKind.COMMAND, ACTUATOR_NAMES[j], value, limit,
                                         action, time_s, False))
        return clamped, self._latch(candidates, (LimitKind.COMMAND,))

    def unchanged_channels(self, time_s: float, age_s: float) -> list[str]:
        """The stroke and force channels whose reading has not changed for longer than
        ``age_s`` (s), by name: a sensor that may have died without tripping yet (the
        frozen check waits ``frozen_channel_s``). Empty while that check is off."""
        if self.frozen_channel_s <= 0 or len(self._changed_s) != len(_SENSOR_NAMES):
            return []
        return [name for name, changed in zip(_SENSOR_NAMES, self._changed_s) if time_s - changed > age_s]

    def kinematics_fault(self, time_s: float) -> list[LimitEvent]:
        """A tick whose strokes give no pose: the new trip, if it is not latched yet."""
        return self._latch([LimitEvent(LimitKind.KINEMATICS, "pose", math.nan, math.nan,
                                       self.sensor_action, time_s, False)], ())
