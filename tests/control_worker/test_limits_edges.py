"""Limits at their edges: each bound, timer and latch exactly where it turns over.

Pure unit tests of :class:`~control_worker.limits.Limits` on hand-made bands (no
simulated box), written to kill the mutants ``make mutate`` found surviving
(docs/mutation-testing.md): a comparison moved by one (``<`` for ``<=``), a
timer not restarted, an event field swapped, a margin halved.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from control_worker.geometry import preset
from control_worker.limits import (BACKOFF_MARGIN, Band, LimitAction, LimitEvent, LimitKind, Limits,
                                   LimitViolation)

ZERO = [0.0] * 6
STROKE_M = 0.02          # stroke band ±20 mm
FORCE_N = 1000.0         # force band ±1 kN
POSE = 0.01              # pose band ±10 mm / ±0.01 rad
LOAD = 500.0             # load band ±500 N / N·m


def _limits(**kwargs) -> Limits:
    """Small symmetric bands; increments 1 mm (Cartesian and stroke)."""
    bands = dict(stroke=Band.symmetric(STROKE_M), force=Band.symmetric(FORCE_N),
                 displacement=Band.symmetric(POSE), load=Band.symmetric(LOAD),
                 increment_cartesian=1e-3, increment_stroke=1e-3)
    bands.update(kwargs)
    return Limits(**bands)


def _one(value: float, j: int = 0) -> list[float]:
    out = [0.0] * 6
    out[j] = value
    return out


# ---- events ----------------------------------------------------------------------------
def test_event_dict_carries_every_field_with_enum_values_as_text():
    event = LimitEvent(LimitKind.FORCE, "Z2", 1200.0, 1000.0, LimitAction.STOP, 1.5, False)
    assert event.to_dict() == {"kind": "actuator-force", "channel": "Z2", "value": 1200.0,
                               "limit": 1000.0, "action": "stop", "time_s": 1.5,
                               "before_motion": False}


def test_event_description_says_when_and_what_was_done():
    tripped = LimitEvent(LimitKind.STROKE, "X1", 0.0215, 0.02, LimitAction.HOLD, 1.25, False)
    refused = LimitEvent(LimitKind.STROKE, "X1", 0.0215, 0.02, LimitAction.HOLD, 1.25, True)
    assert tripped.describe() == ("actuator-stroke limit on X1: 0.0215 beyond 0.02 "
                                  "(tripped at t=1.250 s; action hold)")
    assert "(target refused; action hold)" in refused.describe()
    violation = LimitViolation([tripped, refused])
    assert violation.events == [tripped, refused]
    assert str(violation) == tripped.describe() + "; " + refused.describe()


# ---- bands -----------------------------------------------------------------------------
def test_band_bounds_are_inclusive_and_name_the_bound_crossed():
    band = Band([-1.0] * 6, [2.0] * 6)
    assert band.violations([-1.0, 2.0, 0.0, 0.0, 0.0, 0.0]) == []          # on the bounds: in
    assert _nan_equal(band.violations([-1.5, 2.5, math.nan, 0.0, 0.0, 0.0]),
                      [(0, -1.5, -1.0), (1, 2.5, 2.0), (2, math.nan, 2.0)])    # NaN: the upper


def _nan_equal(got, expected) -> bool:
    """Lists of (channel, value, bound) equal, NaN equal to NaN."""
    return len(got) == len(expected) and all(
        j == k and (v == w or (math.isnan(v) and math.isnan(w))) and b == c
        for (j, v, b), (k, w, c) in zip(got, expected))


def test_band_needs_lower_strictly_below_upper_and_six_finite_numbers():
    with pytest.raises(ValueError, match="^every lower limit must be below its upper limit$"):
        Band([1.0] * 6, [1.0] * 6)
    with pytest.raises(ValueError, match="^lower must be one finite number or six$"):
        Band([0.0] * 5, [1.0] * 5)
    with pytest.raises(ValueError, match="^upper must be one finite number or six$"):
        Band([-1.0] * 6, [1.0] * 5 + [math.inf])
    with pytest.raises(ValueError):                              # not numbers: no band
        Band(["low"] * 6, [1.0] * 6)
    assert Band([-1] * 6, [1] * 6).lower.dtype == np.float64      # whole numbers are taken as floats
    band = Band.symmetric(3.0, LimitAction.STOP)
    assert band.bounds == ((-3.0, 3.0),) * 6 and band.action is LimitAction.STOP
    assert Band.symmetric(3.0).action is LimitAction.HOLD
    assert Band([-1] * 6, [1] * 6, "indicate").action is LimitAction.INDICATE


def test_limits_refuse_settings_out_of_range():
    with pytest.raises(TypeError, match="^stroke must be a Band, got tuple$"):
        _limits(stroke=(-1, 1))
    with pytest.raises(ValueError, match="^increment limits must be positive$"):
        _limits(increment_cartesian=[1e-3] * 5 + [0.0])
    with pytest.raises(ValueError, match="^increment_cartesian must be one finite number or six$"):
        _limits(increment_cartesian=[1e-3] * 5)
    with pytest.raises(ValueError, match="^increment limits must be positive$"):
        _limits(increment_stroke=[1e-3] * 5 + [0.0])
    with pytest.raises(ValueError, match="^increment_stroke must be one finite number or six$"):
        _limits(increment_stroke=[math.nan] * 6)
    with pytest.raises(ValueError, match="^following_error_m must be positive$"):
        _limits(following_error_m=0.0)
    with pytest.raises(ValueError, match="^following_error_time_s must be a finite time ≥ 0 s$"):
        _limits(following_error_time_s=-1e-9)
    with pytest.raises(ValueError, match="^frozen_channel_s must be a finite time ≥ 0 s$"):
        _limits(frozen_channel_s=math.inf)
    with pytest.raises(ValueError, match="^sensor_action cannot be indicate: without a reading there is no tick$"):
        _limits(sensor_action=LimitAction.INDICATE)
    with pytest.raises(ValueError, match="^rated_speed_m_s must be positive$"):
        _limits(rated_speed_m_s=0.0)
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="^max_events must be a positive integer$"):
            _limits(max_events=bad)
    assert _limits(following_error_time_s=0.0, frozen_channel_s=0.0).following_error_time_s == 0.0
    limits = _limits(max_events=1)
    assert limits.events.maxlen == 1 and limits.dropped_events == 0


def test_defaults_for_a_geometry_follow_its_ratings():
    geometry = preset("fifth-scale-left")
    limits = Limits.for_geometry(geometry, stroke_margin=0.5)
    assert limits.stroke.bounds[0] == pytest.approx((-0.0254, 0.0254))
    assert limits.stroke.bounds[3] == pytest.approx((-0.0127, 0.0127))
    assert limits.force.bounds[0] == (-4448.0, 4448.0)
    assert limits.displacement.bounds[0] == pytest.approx((-5 * 0.0508, 5 * 0.0508))
    assert limits.displacement.bounds[3] == pytest.approx((-math.radians(20), math.radians(20)))
    assert limits.load.bounds[5] == (-44480.0, 44480.0)
    assert limits.increment_cartesian.tolist() == pytest.approx([0.010] * 3 + [math.radians(2)] * 3)
    assert limits.increment_stroke.tolist() == [0.010] * 6
    assert list(limits.rated_speed_m_s) == [0.05] * 6
    assert Limits.for_geometry(geometry).stroke.bounds[0] == pytest.approx((-0.98 * 0.0508, 0.98 * 0.0508))


def test_a_custom_box_defaults_to_the_rated_speed_of_the_presets():
    custom = dataclasses.replace(preset("fifth-scale-left"), name="custom")
    assert list(Limits.for_geometry(custom).rated_speed_m_s) == [0.05] * 6


# ---- the event log -----------------------------------------------------------------------
def test_event_log_keeps_the_newest_and_counts_what_it_dropped():
    limits = _limits(max_events=2)
    limits.check_actuators([0.03, 0.03, 0.03, 0.0, 0.0, 0.0], ZERO, None, 1.0)   # three trips
    assert [e.channel for e in limits.events] == ["Y1", "X2"][::-1]
    assert limits.dropped_events == 1
    limits.reset()
    limits.check_actuators(_one(0.05, 5), ZERO, None, 2.0)
    assert [e.channel for e in limits.events] == ["Y1", "Z3"] and limits.dropped_events == 2


# ---- the pure check ------------------------------------------------------------------------
def test_violations_are_pure_and_use_the_bands_not_the_widened_bounds():
    limits = _limits()
    limits.check_actuators(_one(0.025), ZERO, None, 1.0)              # X1 latched, widened
    events_before = list(limits.events)
    got = limits.violations(_one(0.021), _one(-1001.0, 2), _one(0.011, 4), _one(501.0, 5))
    assert [(e.kind, e.channel, e.value, e.limit, e.action, e.time_s, e.before_motion) for e in got] == [
        (LimitKind.STROKE, "X1", 0.021, STROKE_M, LimitAction.HOLD, 0.0, True),
        (LimitKind.FORCE, "Y1", -1001.0, -FORCE_N, LimitAction.HOLD, 0.0, True),
        (LimitKind.DISPLACEMENT, "ry", 0.011, POSE, LimitAction.HOLD, 0.0, True),
        (LimitKind.LOAD, "rz", 501.0, LOAD, LimitAction.HOLD, 0.0, True)]
    assert list(limits.events) == events_before and len(limits.latched) == 1


def test_violations_carry_each_bands_own_action():
    limits = _limits(force=Band.symmetric(FORCE_N, LimitAction.STOP),
                     load=Band.symmetric(LOAD, LimitAction.INDICATE))
    got = limits.violations(ZERO, _one(2000.0), ZERO, _one(600.0))
    assert [(e.kind, e.action) for e in got] == [(LimitKind.FORCE, LimitAction.STOP),
                                                 (LimitKind.LOAD, LimitAction.INDICATE)]


# ---- before motion -------------------------------------------------------------------------
def test_a_path_is_refused_at_its_first_point_out_of_band():
    limits = _limits()
    limits.check_path([ZERO, _one(0.009)], [ZERO, _one(0.019)], 3.0)     # inside: nothing
    assert list(limits.events) == []
    with pytest.raises(LimitViolation) as info:
        limits.check_path([ZERO, _one(0.011, 1), _one(0.02, 2)], [ZERO, ZERO, ZERO], 3.0)
    (event,) = info.value.events
    assert (event.kind, event.channel, event.value, event.time_s, event.before_motion) == (
        LimitKind.DISPLACEMENT, "y", 0.011, 3.0, True)
    with pytest.raises(LimitViolation) as info:
        limits.check_path([ZERO], [_one(-0.021, 3)], 3.0)
    assert [(e.kind, e.channel, e.limit) for e in info.value.events] == [(LimitKind.STROKE, "Z1", -STROKE_M)]
    with pytest.raises(LimitViolation) as info:
        limits.check_path([_one(0.011)], [ZERO])                      # before motion: time 0
    assert info.value.events[0].time_s == 0.0
    with pytest.raises(LimitViolation) as info:
        limits.check_target(_one(0.011), ZERO, ZERO, ZERO)
    assert info.value.events[0].time_s == 0.0


def test_increment_on_its_bound_passes_and_beyond_is_refused_with_its_sign():
    limits = _limits(increment_action=LimitAction.STOP)
    limits.check_target(_one(1e-3), _one(-1e-3), ZERO, ZERO)              # exactly on: allowed
    with pytest.raises(LimitViolation) as info:
        limits.check_target(_one(-1.5e-3, 4), _one(1.5e-3, 2), ZERO, ZERO, 7.0)
    assert [(e.kind, e.channel, e.value, e.limit, e.action, e.time_s) for e in info.value.events] == [
        (LimitKind.INCREMENT, "ry", -1.5e-3, -1e-3, LimitAction.STOP, 7.0),
        (LimitKind.INCREMENT, "Y1", 1.5e-3, 1e-3, LimitAction.STOP, 7.0)]
    with pytest.raises(LimitViolation) as info:
        limits.check_target(ZERO, _one(math.nan, 1), ZERO, ZERO)
    assert {(e.kind, e.channel) for e in info.value.events} == {
        (LimitKind.STROKE, "X2"), (LimitKind.INCREMENT, "X2")}
    assert list(limits.events)[-2:] == info.value.events


def test_target_checks_use_the_band_actions():
    limits = _limits(stroke=Band.symmetric(STROKE_M, LimitAction.STOP),
                     displacement=Band.symmetric(POSE, LimitAction.HYDRAULICS_OFF),
                     increment_cartesian=1.0, increment_stroke=1.0)
    with pytest.raises(LimitViolation) as info:
        limits.check_target(_one(0.02, 5), _one(0.03, 5), ZERO, ZERO)
    assert [(e.kind, e.channel, e.action) for e in info.value.events] == [
        (LimitKind.STROKE, "Z3", LimitAction.STOP), (LimitKind.DISPLACEMENT, "rz", LimitAction.HYDRAULICS_OFF)]


# ---- every tick: actuators ----------------------------------------------------------------------
def test_force_and_sensor_trips_name_their_channel():
    limits = _limits(force=Band.symmetric(FORCE_N, LimitAction.STOP), sensor_action=LimitAction.STOP)
    forces = [0.0, 0.0, 0.0, 0.0, -1500.0, math.inf]
    got = limits.check_actuators(ZERO, forces, None, 4.0)
    assert [(e.kind, e.channel, e.value, e.limit, e.action, e.time_s, e.before_motion) for e in got] == [
        (LimitKind.FORCE, "Z2", -1500.0, -FORCE_N, LimitAction.STOP, 4.0, False),
        (LimitKind.SENSOR, "Z3 force", math.inf, math.inf, LimitAction.STOP, 4.0, False)]


def test_latched_trip_reports_once_then_unlatches_only_on_reset():
    limits = _limits()
    (first,) = limits.check_actuators(_one(0.021), ZERO, None, 1.0)
    assert limits.check_actuators(_one(0.021), ZERO, None, 1.1) == []
    assert limits.latched == [first] and limits.active == [first]
    limits.reset()
    assert limits.latched == [] and limits.check_actuators(_one(0.021), ZERO, None, 1.2) == []


def test_indicate_trip_unlatches_when_back_in_band_and_trips_again_later():
    limits = _limits(stroke=Band.symmetric(STROKE_M, LimitAction.INDICATE))
    (first,) = limits.check_actuators(_one(0.021), ZERO, None, 1.0)
    assert limits.active == [first] and limits.latched == []
    assert limits.check_actuators(_one(0.022), ZERO, None, 1.1) == []     # still out: latched
    assert limits.check_actuators(ZERO, ZERO, None, 1.2) == [] and limits.active == []
    (again,) = limits.check_actuators(_one(0.021), ZERO, None, 1.3)
    assert again.time_s == 1.3
    # an indicate trip never widens its band: the same reading is out of it
    assert limits.violations(_one(0.021), ZERO, ZERO, ZERO)[0].channel == "X1"


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_latched_channel_is_widened_by_the_back_off_margin(sign):
    limits = _limits()
    tripped = sign * 0.025
    limits.check_actuators(_one(tripped, 3), ZERO, None, 1.0)
    margin = BACKOFF_MARGIN * 0.5 * (2 * STROKE_M)                # 0.2 mm
    limits.reset()                                                 # still out: the widening stays
    assert limits.check_actuators(_one(tripped + sign * 0.9 * margin, 3), ZERO, None, 2.0) == []
    # The margin is the readings' only: a target within it, beyond the trip, is refused.
    with pytest.raises(LimitViolation):
        limits.check_target(ZERO, _one(tripped + sign * 0.9 * margin, 3), ZERO, _one(tripped, 3))
    (beyond,) = limits.check_actuators(_one(tripped + sign * 1.1 * margin, 3), ZERO, None, 3.0)
    assert beyond.limit == pytest.approx(tripped + sign * margin)
    assert (beyond.kind, beyond.channel) == (LimitKind.STROKE, "Z1")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_after_a_reset_a_target_must_be_strictly_inward_of_the_tripping_value(sign):
    """A stroke that tripped at 25 mm, reset while still out: a target 0.2 mm beyond it
    (inside the 0.2 mm back-off margin's widened bound) and one on it are refused, naming
    the tripping value; one a micrometre inward is accepted, as is a path back in."""
    limits = _limits()
    tripped = sign * 0.025
    limits.check_actuators(_one(tripped, 3), ZERO, None, 1.0)
    limits.reset()
    for target in (tripped + sign * 0.2e-3, tripped):
        with pytest.raises(LimitViolation) as refused:
            limits.check_target(ZERO, _one(target, 3), ZERO, _one(tripped, 3))
        (event,) = refused.value.events
        assert (event.kind, event.channel, event.value, event.limit) == (
            LimitKind.STROKE, "Z1", target, tripped)
    limits.check_target(ZERO, _one(tripped - sign * 1e-6, 3), ZERO, _one(tripped, 3))
    limits.check_path([ZERO] * 2, [_one(tripped - sign * 1e-6, 3), _one(sign * 0.024, 3)])
    with pytest.raises(LimitViolation):
        limits.check_path([ZERO] * 2, [_one(sign * 0.024, 3), _one(tripped, 3)])
    # The readings keep the margin: holding within it trips nothing.
    assert limits.check_actuators(_one(tripped + sign * 0.1e-3, 3), ZERO, None, 2.0) == []


def test_a_widened_pose_target_must_be_strictly_inward_too():
    limits = _limits()
    limits.check_cartesian(_one(0.012, 1), ZERO, 1.0)                 # y tripped at 12 mm
    limits.reset()
    with pytest.raises(LimitViolation) as refused:
        limits.check_target(_one(0.012, 1), ZERO, _one(0.0119, 1), ZERO)
    assert [(e.kind, e.channel, e.limit) for e in refused.value.events] == [
        (LimitKind.DISPLACEMENT, "y", 0.012)]
    limits.check_target(_one(0.0119, 1), ZERO, _one(0.0119, 1), ZERO)
    # Back in band, the widening goes and the band's own bound is the targets' again.
    limits.check_cartesian(_one(0.009, 1), ZERO, 2.0)
    with pytest.raises(LimitViolation) as refused:
        limits.check_target(_one(0.0101, 1), ZERO, _one(0.0101, 1), ZERO)
    assert refused.value.events[0].limit == POSE


def test_widening_of_other_channels_is_untouched():
    limits = _limits()
    limits.check_actuators(_one(0.025, 1), _one(1200.0, 4), None, 1.0)
    limits.reset()
    # X2 stroke and Z2 force are widened; their neighbours keep the band exactly.
    trips = limits.check_actuators([0.0201, 0.0251, 0.0, 0.0, 0.0, 0.0],
                                   [0.0, 0.0, 0.0, 1001.0, 1201.0, 0.0], None, 2.0)
    assert sorted((e.kind.value, e.channel) for e in trips) == [
        ("actuator-force", "Z1"), ("actuator-stroke", "X1")]


def test_widening_is_dropped_once_the_reading_is_back_in_band():
    limits = _limits()
    limits.check_actuators(_one(-0.025, 2), ZERO, None, 1.0)
    limits.check_cartesian(_one(0.012, 3), _one(-600.0, 1), 1.0)
    limits.reset()
    limits.check_actuators(_one(-0.019, 2), ZERO, None, 2.0)      # back inside its band
    limits.check_cartesian(_one(0.009, 3), _one(-499.0, 1), 2.0)
    (stroke,) = limits.check_actuators(_one(-0.0201, 2), ZERO, None, 3.0)
    assert (stroke.channel, stroke.limit) == ("Y1", -STROKE_M)
    got = limits.check_cartesian(_one(0.0101, 3), _one(-501.0, 1), 3.0)
    assert [(e.kind, e.channel, e.limit) for e in got] == [
        (LimitKind.DISPLACEMENT, "rx", POSE), (LimitKind.LOAD, "y", -LOAD)]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_reading_back_on_its_bound_is_back_in_band(sign):
    limits = _limits()
    limits.check_actuators(_one(sign * 0.025), ZERO, None, 1.0)
    limits.reset()
    limits.check_actuators(_one(sign * STROKE_M), ZERO, None, 2.0)   # exactly on the band's bound
    (event,) = limits.check_actuators(_one(sign * 0.0201), ZERO, None, 3.0)
    assert event.limit == sign * STROKE_M


def test_widening_stays_while_the_trip_is_latched():
    limits = _limits()
    limits.check_actuators(_one(0.025), ZERO, None, 1.0)
    limits.check_actuators(ZERO, ZERO, None, 1.1)                 # back in band, still latched
    limits.reset()
    assert limits.check_actuators(_one(0.0251), ZERO, None, 2.0) == []


# ---- every tick: frozen channels ------------------------------------------------------------------
def test_frozen_channel_trips_only_after_the_time_has_passed():
    limits = _limits(frozen_channel_s=0.5, sensor_action=LimitAction.STOP)
    strokes = [1e-3, 2e-3, 3e-3, 4e-3, 5e-3, 6e-3]
    forces = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    moving = list(strokes)
    for k in range(6):
        moving[0] += 1e-6                                        # X1 stroke changes every tick
        assert limits.check_actuators(list(moving), forces, None, 0.1 * k) == []   # up to 0.5 s: none
    got = limits.check_actuators([moving[0] + 1e-6] + strokes[1:], forces, None, 0.51)
    assert len(got) == 11 and "X1 stroke" not in {e.channel for e in got}
    assert all((e.kind, e.limit, e.action, e.time_s, e.before_motion) == (
        LimitKind.SENSOR, 0.5, LimitAction.STOP, 0.51, False) for e in got)
    assert got[0].channel == "X2 stroke" and got[0].value == 2e-3
    assert got[-1].channel == "Z3 force" and got[-1].value == 60.0


def test_frozen_timer_restarts_when_a_reading_changes_and_on_reset():
    limits = _limits(frozen_channel_s=0.5)
    forces = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0]
    limits.check_actuators(ZERO, forces, None, 0.0)
    limits.check_actuators(ZERO, forces, None, 0.4)
    changed = [11.0] + forces[1:]
    limits.check_actuators(ZERO, changed, None, 0.45)               # X1 force moved at 0.45 s
    got = limits.check_actuators(ZERO, changed, None, 0.6)
    assert "X1 force" not in {e.channel for e in got} and "X2 force" in {e.channel for e in got}
    limits.reset()                                                   # the operator restarts the watch
    assert limits.check_actuators(ZERO, changed, None, 0.7) == []
    assert limits.check_actuators(ZERO, changed, None, 1.1) == []
    assert len(limits.check_actuators(ZERO, changed, None, 1.3)) == 12


def test_frozen_check_is_off_at_zero():
    limits = _limits(frozen_channel_s=0.0)
    for t in (0.0, 10.0, 20.0):
        assert limits.check_actuators(ZERO, ZERO, None, t) == []


# ---- every tick: following error --------------------------------------------------------------------
def test_following_error_trips_after_its_time_with_the_signed_bound():
    limits = _limits(following_error_m=1e-3, following_error_time_s=0.25,
                     following_error_action=LimitAction.STOP)
    errors = [0.0, 0.0, -1.5e-3, 0.0, 1e-3, 0.0]                  # Z2 on its bound: no error
    assert limits.check_actuators(ZERO, ZERO, errors, 1.0) == []    # Y1's timer starts
    assert limits.check_actuators(ZERO, ZERO, errors, 1.125) == []
    (event,) = limits.check_actuators(ZERO, ZERO, errors, 1.25)     # exactly 0.25 s later
    assert (event.kind, event.channel, event.value, event.limit, event.action, event.time_s) == (
        LimitKind.FOLLOWING_ERROR, "Y1", -1.5e-3, -1e-3, LimitAction.STOP, 1.25)


def test_following_timer_restarts_when_the_error_comes_back_or_is_not_checked():
    limits = _limits(following_error_m=1e-3, following_error_time_s=0.25)
    big, small = _one(2e-3, 5), ZERO
    limits.check_actuators(ZERO, ZERO, big, 0.0)
    limits.check_actuators(ZERO, ZERO, small, 0.125)               # back within: timer stops
    limits.check_actuators(ZERO, ZERO, big, 0.25)
    assert limits.check_actuators(ZERO, ZERO, big, 0.375) == []    # 0.125 s since the restart
    limits.check_actuators(ZERO, ZERO, None, 0.5)                   # pressure off: not checked
    limits.check_actuators(ZERO, ZERO, big, 0.625)
    assert limits.check_actuators(ZERO, ZERO, big, 0.75) == []
    (event,) = limits.check_actuators(ZERO, ZERO, big, 0.875)
    assert (event.channel, event.time_s) == ("Z3", 0.875)


def test_following_timer_restarts_on_reset():
    limits = _limits(following_error_m=1e-3, following_error_time_s=0.25)
    big = _one(-2e-3, 1)
    limits.check_actuators(ZERO, ZERO, big, 0.0)
    limits.reset()
    limits.check_actuators(ZERO, ZERO, big, 0.125)
    assert limits.check_actuators(ZERO, ZERO, big, 0.25) == []
    assert [e.channel for e in limits.check_actuators(ZERO, ZERO, big, 0.375)] == ["X2"]


def test_following_error_is_not_checked_on_a_dead_stroke_channel():
    limits = _limits(following_error_m=1e-3, following_error_time_s=0.0)
    errors = [math.nan, 5e-3, 0.0, 0.0, 0.0, 0.0]
    strokes = [math.nan, 0.0, 0.0, 0.0, 0.0, 0.0]
    got = limits.check_actuators(strokes, ZERO, errors, 0.0)
    assert [(e.kind, e.channel) for e in got] == [(LimitKind.SENSOR, "X1 stroke")]
    # X2's timer started at 0 s; with a 0 s setting it trips on the next tick
    got = limits.check_actuators(strokes, ZERO, errors, 0.001)
    assert [(e.kind, e.channel) for e in got] == [(LimitKind.FOLLOWING_ERROR, "X2")]
    # a latched sensor trip silences the channel's following error even with a finite error
    limits2 = _limits(following_error_m=1e-3, following_error_time_s=0.0)
    limits2.check_actuators(_one(math.nan, 4), ZERO, _one(5e-3, 4), 0.0)
    assert limits2.check_actuators(_one(0.0, 4), ZERO, _one(5e-3, 4), 0.1) == []
    assert limits2.check_actuators(_one(0.0, 4), ZERO, _one(5e-3, 4), 0.2) == []


# ---- every tick: Cartesian, commands, kinematics --------------------------------------------------
def test_cartesian_trips_name_their_axis_and_band_action():
    limits = _limits(displacement=Band.symmetric(POSE, LimitAction.STOP),
                     load=Band.symmetric(LOAD, LimitAction.HYDRAULICS_OFF))
    got = limits.check_cartesian(_one(-0.02, 2), _one(700.0, 3), 5.0)
    assert [(e.kind, e.channel, e.value, e.limit, e.action, e.time_s, e.before_motion) for e in got] == [
        (LimitKind.DISPLACEMENT, "z", -0.02, -POSE, LimitAction.STOP, 5.0, False),
        (LimitKind.LOAD, "rx", 700.0, LOAD, LimitAction.HYDRAULICS_OFF, 5.0, False)]
    assert limits.check_cartesian(_one(-0.02, 2), _one(700.0, 3), 5.1) == []


def test_cartesian_indicate_unlatches_in_band():
    limits = _limits(load=Band.symmetric(LOAD, LimitAction.INDICATE))
    limits.check_cartesian(ZERO, _one(501.0), 1.0)
    assert len(limits.active) == 1
    limits.check_cartesian(ZERO, ZERO, 1.1)
    assert limits.active == []


def test_commands_are_clamped_to_the_stroke_band_with_a_trip():
    limits = _limits(stroke=Band.symmetric(STROKE_M, LimitAction.STOP), sensor_action=LimitAction.HYDRAULICS_OFF)
    inside = [0.02, -0.02, 0.0, 0.0, 0.0, 0.0]
    assert limits.check_commands(inside, 1.0) == (inside, [])
    clamped, got = limits.check_commands([0.03, -0.03, math.nan, 0.0, 0.0, 0.0], 2.0)
    assert clamped[:2] == [STROKE_M, -STROKE_M] and clamped[3:] == [0.0] * 3
    assert clamped[2] == STROKE_M                                      # a NaN command goes to a bound
    assert [(e.kind, e.channel, e.limit, e.action, e.time_s) for e in got] == [
        (LimitKind.COMMAND, "X1", STROKE_M, LimitAction.STOP, 2.0),
        (LimitKind.COMMAND, "X2", -STROKE_M, LimitAction.STOP, 2.0),
        (LimitKind.COMMAND, "Y1", STROKE_M, LimitAction.HYDRAULICS_OFF, 2.0)]
    assert limits.check_commands([0.03] + [0.0] * 5, 2.1)[1] == []     # latched: once


def test_indicate_command_trip_unlatches_once_commands_are_back_inside():
    limits = _limits(stroke=Band.symmetric(STROKE_M, LimitAction.INDICATE))
    limits.check_commands(_one(0.03), 1.0)
    assert [e.kind for e in limits.active] == [LimitKind.COMMAND]
    limits.check_commands(ZERO, 1.1)
    assert limits.active == []
    assert len(limits.check_commands(_one(0.03), 1.2)[1]) == 1


def test_kinematics_fault_trips_once_with_the_sensor_action():
    limits = _limits(sensor_action=LimitAction.STOP)
    (event,) = limits.kinematics_fault(3.5)
    assert (event.kind, event.channel, event.action, event.time_s, event.before_motion) == (
        LimitKind.KINEMATICS, "pose", LimitAction.STOP, 3.5, False)
    assert math.isnan(event.value) and math.isnan(event.limit)
    assert limits.kinematics_fault(3.6) == [] and limits.latched == [event]
    assert list(limits.events) == [event]


def test_replacing_a_band_takes_effect_at_the_next_tick():
    limits = _limits()
    limits.force = Band.symmetric(2000.0)
    limits.force = Band.symmetric(300.0)
    (event,) = limits.check_actuators(ZERO, _one(350.0), None, 1.0)
    assert (event.kind, event.limit) == (LimitKind.FORCE, 300.0)
    limits.load = Band.symmetric(100.0)
    limits.displacement = Band.symmetric(1e-3)
    got = limits.check_cartesian(_one(2e-3), _one(150.0, 5), 1.0)
    assert [(e.kind, e.limit) for e in got] == [(LimitKind.DISPLACEMENT, 1e-3), (LimitKind.LOAD, 100.0)]
    limits.stroke = Band.symmetric(1e-3)
    assert limits.check_commands(_one(2e-3), 1.0)[0][0] == 1e-3
    assert np.allclose(limits.stroke.upper, 1e-3)
    assert [limits.stroke.action, limits.force.action] == [LimitAction.HOLD, LimitAction.HOLD]
    with pytest.raises(TypeError, match="^force must be a Band, got tuple$"):
        limits.force = (-1.0, 1.0)
    assert limits.force.bounds[0] == (-300.0, 300.0)                     # nothing changed
