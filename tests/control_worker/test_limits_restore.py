"""Latched trips saved and restored across a worker restart, and the generation
counter that tells a caller they changed.

A new :class:`~control_worker.limits.Limits` from the same settings, given the
old one's :meth:`latched_state` through JSON, must behave as the old one did:
the same trips latched (motion refused until reset), the same targets refused,
and after the reset the same back-off (targets strictly inward of the tripping
value, readings within the margin).
"""

from __future__ import annotations

import json
import math

import pytest

from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import ControllerStopped
from control_worker.limits import Band, LimitAction, LimitEvent, LimitKind, Limits, LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

ZERO = [0.0] * 6
STROKE_M = 0.02
FORCE_N = 1000.0
POSE = 0.01
LOAD = 500.0


def _limits() -> Limits:
    return Limits(stroke=Band.symmetric(STROKE_M), force=Band.symmetric(FORCE_N, LimitAction.STOP),
                  displacement=Band.symmetric(POSE), load=Band.symmetric(LOAD, LimitAction.INDICATE),
                  increment_cartesian=1e-3, increment_stroke=1e-3)


def _one(value: float, j: int = 0) -> list[float]:
    out = [0.0] * 6
    out[j] = value
    return out


def _tripped() -> Limits:
    """X1 stroke at +25 mm (hold), Z2 force at −1.2 kN (stop), rx at 12 mrad (hold)."""
    limits = _limits()
    limits.check_actuators(_one(0.025), _one(-1200.0, 4), None, 1.0)
    limits.check_cartesian(_one(0.012, 3), ZERO, 1.0)
    return limits


def _through_json(limits: Limits) -> Limits:
    text = json.dumps(limits.latched_state(), allow_nan=False)       # strict JSON
    fresh = _limits()
    fresh.restore_latched(json.loads(text))
    return fresh


def _refusal(limits: Limits, pose, strokes, previous_pose, previous_strokes):
    with pytest.raises(LimitViolation) as refused:
        limits.check_target(pose, strokes, previous_pose, previous_strokes, 5.0)
    return refused.value.events


# ---- generation ------------------------------------------------------------------------------
def test_generation_counts_latches_unlatches_resets_and_narrowing():
    limits = _limits()
    assert limits.generation == 0
    limits.check_actuators(ZERO, ZERO, None, 0.0)
    limits.reset()                                                  # nothing latched: no change
    assert limits.generation == 0
    limits.check_actuators(_one(0.025), ZERO, None, 1.0)            # latched and widened
    assert limits.generation == 1
    limits.check_actuators(_one(0.025), ZERO, None, 1.1)            # still latched: no change
    assert limits.generation == 1
    limits.reset()
    assert limits.generation == 2
    limits.check_actuators(_one(0.0251), ZERO, None, 1.2)           # within the widened bound
    assert limits.generation == 2
    limits.check_actuators(ZERO, ZERO, None, 1.3)                   # back in band: widening dropped
    assert limits.generation == 3
    limits.check_cartesian(ZERO, _one(600.0), 1.4)                  # an indicate latches ...
    assert limits.generation == 4
    limits.check_cartesian(ZERO, ZERO, 1.5)                         # ... and unlatches in band
    assert limits.generation == 5 and limits.active == []
    with pytest.raises(LimitViolation):
        limits.check_target(ZERO, _one(0.03), ZERO, ZERO)           # a refusal latches nothing
    assert limits.generation == 5


# ---- round trip ------------------------------------------------------------------------------
def test_the_state_round_trips_through_json_into_fresh_limits():
    old = _tripped()
    fresh = _through_json(old)
    assert fresh.latched == old.latched and len(fresh.latched) == 3
    assert fresh.latched_state() == old.latched_state()
    assert fresh.generation == 1 and list(fresh.events) == []       # restored, not recorded again
    # The same target refused the same way, with the same events.
    args = (_one(0.0119, 3), _one(0.0252), _one(0.0119, 3), _one(0.0249))
    assert _refusal(fresh, *args) == _refusal(old, *args)
    # Latched: nothing trips again while the box holds where it tripped.
    for limits in (old, fresh):
        assert limits.check_actuators(_one(0.025), _one(-1200.0, 4), None, 6.0) == []
        assert limits.check_cartesian(_one(0.012, 3), ZERO, 6.0) == []


def test_after_the_reset_both_back_off_the_same_way():
    old = _tripped()
    fresh = _through_json(old)
    for limits in (old, fresh):
        limits.reset()
        assert limits.latched == []
        # Targets: strictly inward of the tripping value; 0.2 mm beyond it and on it refused.
        for target in (0.0252, 0.025):
            (event,) = _refusal(limits, ZERO, _one(target), ZERO, _one(0.025))
            assert (event.channel, event.value, event.limit) == ("X1", target, 0.025)
        limits.check_target(ZERO, _one(0.0249), ZERO, _one(0.025))
        (event,) = _refusal(limits, _one(0.012, 3), ZERO, _one(0.0119, 3), ZERO)
        assert (event.kind, event.limit) == (LimitKind.DISPLACEMENT, 0.012)
        # Readings: within the margin nothing trips; beyond the widened bound it does.
        assert limits.check_actuators(_one(0.0251), _one(-1205.0, 4), None, 7.0) == []
        (beyond,) = limits.check_actuators(_one(0.0253), _one(-1205.0, 4), None, 7.1)
        assert (beyond.channel, beyond.limit) == ("X1", pytest.approx(0.0252))
    assert fresh.latched_state() == old.latched_state()


def test_non_finite_trips_are_saved_as_strict_json():
    old = _limits()
    old.check_actuators([math.nan] + [0.0] * 5, ZERO, None, 1.0)    # a dead X1 stroke reading
    old.kinematics_fault(1.0)
    state = json.loads(json.dumps(old.latched_state(), allow_nan=False))
    assert {(e["kind"], e["value"], e["limit"]) for e in state["events"]} == {
        ("sensor", "NaN", "Infinity"), ("kinematics", "NaN", "NaN")}
    assert state["widened"] == []                                   # nothing to widen to
    fresh = _limits()
    fresh.restore_latched(state)
    assert [e.describe() for e in fresh.latched] == [e.describe() for e in old.latched]
    assert math.isnan(fresh.latched[0].value) and fresh.latched[0].limit == math.inf


def test_a_restored_runner_refuses_motion_until_reset():
    config = SimulatedBoxConfig(specimen=SpecimenModel(kind="none"))
    old = start_box(config, RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.1))
    old.limits.check_actuators(_one(old.limits.stroke.upper[0] + 1e-4), ZERO, None, old.time_s)
    state = json.loads(json.dumps(old.limits.latched_state(), allow_nan=False))
    new = start_box(config, RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.1))
    new.limits.restore_latched(state)
    with pytest.raises(ControllerStopped, match="latched; reset before the next step"):
        new.start_stroke_step(new.target_strokes)
    new.reset()
    new.start_stroke_step(new.target_strokes + 1e-4)                 # inward and small: it runs
    assert new.activity is not None


# ---- what is refused ----------------------------------------------------------------------------
def _state(**changes) -> dict:
    state = _tripped().latched_state()
    state["events"][0].update(changes.pop("event", {}))
    state["widened"][0].update(changes.pop("widened", {}))
    return state


@pytest.mark.parametrize("state, message", [
    ([], "a dict with 'events' and 'widened'"),
    ({"events": []}, "a dict with 'events' and 'widened'"),
    ({"events": {}, "widened": []}, "must be lists"),
    (_state(event={"channel": "X7"}), "unknown channel 'X7'"),
    (_state(event={"kind": "actuator-torque"}), "actuator-torque"),
    (_state(event={"action": "panic"}), "panic"),
    (_state(event={"value": "lots"}), "value must be a number"),
    (_state(event={"time_s": "Infinity"}), "time_s must be finite"),
    (_state(event={"extra": 1}), "fields"),
    (_state(widened={"channel": "q"}), "unknown channel 'q'"),
    (_state(widened={"kind": "following-error"}), "no band to widen"),
    (_state(widened={"bound": 0.0249}), "not beyond its tripping value"),
    (_state(widened={"bound": "NaN"}), "must be finite"),
    (_state(widened={"tripped": 0.03, "bound": 0.03}), "must be finite and beyond"),
])
def test_a_bad_state_is_refused_and_changes_nothing(state, message):
    limits = _limits()
    with pytest.raises(ValueError, match=message):
        limits.restore_latched(state)
    assert limits.active == [] and limits.generation == 0 and limits.latched_state() == {
        "events": [], "widened": []}


def test_an_empty_state_changes_nothing_and_present_latches_stay():
    limits = _limits()
    limits.restore_latched({"events": [], "widened": []})
    assert limits.generation == 0
    (present,) = limits.check_actuators(_one(0.021), ZERO, None, 0.5)
    limits.restore_latched(_tripped().latched_state())
    x1 = [e for e in limits.latched if e.channel == "X1"]
    assert x1 == [present]                                          # the present one, not the saved
    assert len(limits.latched) == 3 and limits.generation == 2


def test_a_widening_inside_a_wider_band_is_not_restored():
    state = _tripped().latched_state()
    wider = Limits(stroke=Band.symmetric(0.03), force=Band.symmetric(FORCE_N, LimitAction.STOP),
                   displacement=Band.symmetric(POSE), load=Band.symmetric(LOAD, LimitAction.INDICATE),
                   increment_cartesian=1e-3, increment_stroke=1e-3)
    wider.restore_latched(state)
    assert {w["channel"] for w in wider.latched_state()["widened"]} == {"Z2", "rx"}
    wider.reset()
    (event,) = wider.check_actuators(_one(0.0301), ZERO, None, 1.0)   # the band's bound, not 25.2 mm
    assert event.limit == 0.03


def test_event_from_dict_inverts_to_dict():
    event = LimitEvent(LimitKind.FOLLOWING_ERROR, "Y2", -2.5e-3, -2e-3, LimitAction.STOP, 3.25, False)
    assert LimitEvent.from_dict(event.to_dict()) == event
    with pytest.raises(ValueError, match="must be a dict"):
        LimitEvent.from_dict(["following-error"])
    with pytest.raises(ValueError, match="before_motion a bool"):
        LimitEvent.from_dict({**event.to_dict(), "before_motion": 0})
