"""StepRunner under faults: windup, wild commands, following error, latched trips
with back-off, readings that are not numbers, frozen channels, kinematics failures.

Every case runs on the simulated box; a fault is injected by wrapping the DAQ.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.control.auto_balance import AutoBalanceTimeout
from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import MixedModeNotConverged
from control_worker.control.ramp_hold import (DEFAULT_TOLERANCE_M, ConvergenceTimeout,
                                              RampHoldSettings)
from control_worker.control.step_runner import ControllerStopped
from control_worker.hardware.daq import Pressure
from control_worker.kinematics import KinematicsError
from control_worker.limits import Band, LimitAction, LimitKind, Limits, LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SensorModel, SimulatedBoxConfig, SpecimenModel

FAST = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2, convergence_timeout_s=10.0)
COLUMN = SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column"))


class FaultyDaq:
    """Wraps a DAQ; records what is written and overrides chosen readings.

    ``faults[("stroke" | "force", j)] = value`` replaces that reading from the
    next read on; a value of None freezes it at the last true reading.
    """

    def __init__(self, daq):
        self._daq = daq
        self.faults: dict[tuple[str, int], float | None] = {}
        self.commands: list[list[float]] = []
        self.last_strokes: list[float] = []
        self._frozen: dict[tuple[str, int], float] = {}

    def __getattr__(self, name):
        return getattr(self._daq, name)

    def _apply(self, name: str, values: list[float]) -> list[float]:
        values = list(values)
        for (which, j), value in self.faults.items():
            if which == name:
                values[j] = self._frozen.setdefault((which, j), values[j]) if value is None else value
        return values

    def read_strokes(self):
        self.last_strokes = self._apply("stroke", self._daq.read_strokes())
        return self.last_strokes

    def read_forces(self):
        return self._apply("force", self._daq.read_forces())

    def write_commands(self, strokes):
        self.commands.append(list(strokes))
        self._daq.write_commands(strokes)


def _runner(config: SimulatedBoxConfig = COLUMN, settings: RampHoldSettings = FAST, **limits):
    runner = start_box(config, settings)
    if limits:
        base = runner.limits
        runner.limits = Limits(base.stroke, base.force, base.displacement, base.load,
                               base.increment_cartesian, base.increment_stroke, **limits)
    runner.daq = FaultyDaq(runner.daq)
    return runner


def _held_at_measured(runner, strokes) -> None:
    np.testing.assert_allclose(runner.command, np.array(strokes) + runner.balance_offset, atol=1e-12)
    np.testing.assert_array_equal(runner.integrator, runner.balance_offset)


# ---- windup, command checks, following error ----------------------------------------------
def test_stalled_step_does_not_overshoot_when_pressure_rises():
    # At low pressure a 1.5 mm step on the aluminium column
    # stalls near 1.6 kN; after the timeout the held command must not carry a
    # wound-up integrator into high pressure (it drove x to 1.82 mm).
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5, convergence_timeout_s=10.0)
    runner = start_box(COLUMN, settings)
    runner.set_pressure(Pressure.LOW)
    runner.hold(500)
    with pytest.raises(ConvergenceTimeout, match="holding at the measured strokes"):    # as it does
        runner.run_step([1.5e-3, 0, 0, 0, 0, 0])
    strokes = runner.daq.read_strokes()
    assert np.abs(np.array(runner.command) - strokes).max() < 5e-5      # held where the pistons are
    np.testing.assert_array_equal(runner.integrator, runner.balance_offset)
    runner.set_pressure(Pressure.HIGH)
    x = []
    for _ in range(2000):
        runner.hold(1)
        x.append(runner.measured[2][0])
    assert max(x) <= 1.5e-3 + DEFAULT_TOLERANCE_M[0]


def test_integrator_correction_is_clamped_per_step():
    limit = 5e-5
    settings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2, convergence_timeout_s=1.0,
                                integrator_limit_m=limit)
    runner = start_box(COLUMN, settings)
    runner.start_step([2e-3, 0, 0, 0, 0, 0])
    step = runner.activity.step
    start = np.array(step.integrator)
    worst = 0.0
    with pytest.raises(ConvergenceTimeout):
        while True:
            runner._advance()
            worst = max(worst, np.abs(np.array(step.integrator) - start).max())
    # The 2 mm step needs 0.5 mm of correction in Z1: the clamp holds it at 0.05 mm.
    assert worst == pytest.approx(limit, rel=1e-12)


def test_command_beyond_the_stroke_band_is_clamped_trips_and_is_never_written():
    runner = _runner()
    upper = 1e-3
    runner.limits.stroke = Band([-0.049] * 6, [upper] + [0.024] * 5)
    runner.start_stroke_step(runner.target_strokes)
    wild = [0.005] + list(runner.command[1:])              # a bug upstream asks for 5 mm of X1
    runner.activity.update = lambda *args: wild
    with pytest.raises(LimitViolation) as info:
        runner._drive()
    (event,) = info.value.events
    assert (event.kind, event.channel, event.limit) == (LimitKind.COMMAND, "X1", upper)
    assert max(c[0] for c in runner.daq.commands) <= upper
    assert runner.activity is None
    _held_at_measured(runner, runner.daq.last_strokes)


def test_command_change_per_tick_follows_the_rated_speed():
    runner = _runner()
    cap = 0.05 * runner.daq.period_s * 1.1                # 50 mm/s rated, 10 % margin: 55 µm
    assert runner.max_command_step_m == pytest.approx([cap] * 6)
    runner.start_stroke_step(runner.target_strokes)
    jump = [runner.command[0] + 0.002] + list(runner.command[1:])
    runner.activity.update = lambda *args: jump
    before, start = len(runner.daq.commands), runner.command[0]
    for _ in range(50):
        runner._advance()
    written = np.array([start] + [c[0] for c in runner.daq.commands[before:]])
    steps = np.diff(written)
    assert steps.max() <= cap * (1 + 1e-12) and steps.max() > 0.9 * cap
    assert written[-1] == pytest.approx(jump[0])          # the jump arrives, as a slope


def test_a_ramp_faster_than_the_rated_speed_is_refused_before_motion():
    """A 3 mm stroke step over a 50 ms ramp: the half-sine's peak π/2·3 mm/0.05 s =
    94 mm/s of a 50 mm/s actuator. The per-tick cap would have made a slope of it
    silently; it is refused, naming the shortest ramp the box can follow, which runs."""
    runner = _runner()
    target = runner.target_strokes + np.array([3e-3, -3e-3, 1e-3, 0, 0, 0])
    command, ticks, events = list(runner.command), runner.tick_count, len(runner.limits.events)
    with pytest.raises(ValueError) as refused:
        runner.start_stroke_step(target, RampHoldSettings(ramp_time_s=0.05, hold_time_s=0.1))
    assert str(refused.value) == ("ramp too fast for X1: 94.2 mm/s peak (π/2 × 3 mm over 0.05 s), "
                                  "rated 50 mm/s; the shortest ramp time the box can follow is 0.0943 s")
    assert runner.activity is None and runner.command == command and runner.tick_count == ticks
    assert len(runner.limits.events) == events                      # not a limit trip
    result = runner.run_stroke_step(target, RampHoldSettings(ramp_time_s=0.0943, hold_time_s=0.1,
                                                             convergence_timeout_s=10.0))
    assert result.converged


def test_a_cartesian_step_and_so_a_playlist_is_checked_too():
    runner = _runner()
    with pytest.raises(ValueError, match=r"ramp too fast for X\d: .* the shortest ramp time the box "
                                         r"can follow is 0\.2\d+ s"):
        runner.start_step([0.008, 0, 0, 0, 0, 0], RampHoldSettings(ramp_time_s=0.1))
    assert runner.activity is None
    runner.start_step([0.008, 0, 0, 0, 0, 0], RampHoldSettings(ramp_time_s=0.4))   # 31 mm/s
    assert runner.activity is not None


def test_following_error_trips_and_holds():
    runner = _runner(following_error_m=2e-4, following_error_time_s=0.05)
    runner.start_step([2e-3, 0, 0, 0, 0, 0])
    runner._advance()
    runner.daq.faults[("stroke", 0)] = None                # X1 seen stalled; the ramp runs on
    with pytest.raises(LimitViolation) as info:
        runner._drive()
    events = info.value.events
    assert {e.kind for e in events} == {LimitKind.FOLLOWING_ERROR}
    assert all(e.action is LimitAction.HOLD and abs(e.value) > 2e-4 for e in events)
    _held_at_measured(runner, runner.daq.last_strokes)


def test_no_following_error_with_pressure_off():
    """With pressure off the pistons cannot follow: a platform resting askew of its
    command (as after power-up) must not trip before auto-balance can run, and the
    timer starts afresh when pressure comes back."""
    runner = _runner(following_error_m=2e-4, following_error_time_s=0.05)
    runner.daq.set_pressure(Pressure.OFF)
    runner.command = [c + 1e-3 for c in runner.command]     # 1 mm from every stroke, pressure off
    runner.hold(500)
    assert not runner.limits.events
    assert runner.limits._following_since == [None] * 6


# ---- latched trips, back-off, bounded events ----------------------------------------------
def test_a_trip_is_latched_then_backs_off_only_inwards():
    runner = _runner()
    runner.run_step([2e-3, 0, 0, 0, 0, 0])
    forces = np.abs(runner.measured[1])
    runner.limits.force = Band.symmetric(0.5 * forces.max())   # the held load is now out of band
    with pytest.raises(LimitViolation) as info:
        runner.hold(1)
    first = info.value.events
    assert first and {e.kind for e in first} == {LimitKind.FORCE}
    count = len(runner.limits.events)
    runner.hold(1000)                                       # still out of band: no new event, no raise
    assert runner.limits.violations(*runner.measured)
    assert len(runner.limits.events) == count
    assert runner.limit_bits == 1 << list(LimitKind).index(LimitKind.FORCE)
    assert runner.phase == "stopped"                        # the operator sees it: reset first
    with pytest.raises(ControllerStopped, match="latched"):
        runner.run_step([0.0] * 6)
    runner.reset()
    assert runner.phase == "idle"
    with pytest.raises(LimitViolation) as info:            # further out: trips on the way
        runner.run_step([3e-3, 0, 0, 0, 0, 0])
    # Tripped where the force crossed its widened bound (the load at the first
    # trip + 1 % of the band), short of the 3 mm asked for.
    assert all(abs(e.value) - abs(e.limit) < 30.0 for e in info.value.events)
    assert {e.kind for e in info.value.events} == {LimitKind.FORCE}
    assert all(abs(e.limit) < 1.02 * forces.max() for e in info.value.events)
    assert runner.measured[2][0] < 2.8e-3
    runner.reset()
    result = runner.run_step([0.0] * 6)                    # back inside: runs to the end
    assert result.converged
    assert not runner.limits.latched


def test_stroke_beyond_its_band_may_only_come_back():
    runner = _runner()
    runner.run_stroke_step([2e-3, 2e-3, 0, 0, 0, 0])
    runner.limits.stroke = Band([-0.049] * 6, [1e-3] * 2 + [0.024] * 4)
    with pytest.raises(LimitViolation):
        runner.hold(1)
    runner.reset()
    with pytest.raises(LimitViolation) as info:            # further out: refused before motion
        runner.run_stroke_step([3e-3, 3e-3, 0, 0, 0, 0])
    assert all(e.before_motion for e in info.value.events)
    result = runner.run_stroke_step([0.0] * 6)             # today this died on its first tick
    assert result.converged and not runner.limits.latched


def test_event_list_is_bounded():
    limits = Limits.for_geometry(start_box(COLUMN, FAST).kinematics.geometry)
    limits = Limits(limits.stroke, limits.force, limits.displacement, limits.load,
                    limits.increment_cartesian, limits.increment_stroke, max_events=5)
    for k in range(8):
        with pytest.raises(LimitViolation):
            limits.check_target([0.0] * 6, [0.1] + [0.0] * 5, [0.0] * 6, [0.1] + [0.0] * 5, float(k))
    assert len(limits.events) == 5 and limits.dropped_events == 3
    assert [e.time_s for e in limits.events] == [3.0, 4.0, 5.0, 6.0, 7.0]


def test_violations_is_pure():
    runner = _runner()
    limits = runner.limits
    state = ([0.1] + [0.0] * 5, [0.0] * 6, [0.0] * 6, [0.0] * 6)
    (event,) = limits.violations(*state)
    assert (event.kind, event.channel) == (LimitKind.STROKE, "X1")
    assert not limits.events and not limits.latched
    assert limits.violations(*state) == [event]


# ---- sensors and kinematics inside the tick -----------------------------------------------
@pytest.mark.parametrize("which, j, value", [
    ("stroke", 0, math.nan), ("stroke", 5, math.inf), ("force", 2, math.nan), ("force", 4, -math.inf)])
def test_bad_reading_is_a_sensor_trip_before_kinematics(which, j, value):
    runner = _runner()
    seen = []
    tick_pose = runner.kinematics.tick_pose
    runner.kinematics.tick_pose = lambda strokes: seen.append(list(strokes)) or tick_pose(strokes)
    runner.start_step([1e-3, 0, 0, 0, 0, 0])
    for _ in range(200):
        runner._advance()
    runner.daq.faults[(which, j)] = value
    with pytest.raises(LimitViolation) as info:
        runner._drive()
    (event,) = info.value.events
    assert (event.kind, event.channel) == (LimitKind.SENSOR, f"{'X1 X2 Y1 Z1 Z2 Z3'.split()[j]} {which}")
    assert all(math.isfinite(v) for strokes in seen for v in strokes)   # never reached the kinematics
    assert all(math.isfinite(c) for c in runner.command)
    held = list(runner.command)
    # Latched: holds quietly, also past the following-error time (a channel that is
    # not a number has no following error of its own: its sensor trip says it all).
    runner.hold(round(2 * runner.limits.following_error_time_s / runner.daq.period_s))
    assert runner.command == held and len(runner.limits.events) == 1


def test_frozen_channel_trips_when_enabled():
    runner = _runner(frozen_channel_s=0.05)
    runner.hold(300)                                        # noisy sensors: nothing frozen
    assert not runner.limits.events
    runner.daq.faults[("stroke", 3)] = None
    with pytest.raises(LimitViolation) as info:
        runner.hold(100)
    (event,) = info.value.events
    assert (event.kind, event.channel) == (LimitKind.SENSOR, "Z1 stroke")
    assert event.time_s == pytest.approx(runner.time_s, abs=0.002)


def test_frozen_check_off_by_default_on_a_noiseless_box():
    quiet = SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column"),
                               sensors=SensorModel(lvdt_noise_m=0.0, load_cell_noise_n=0.0))
    runner = _runner(quiet)
    runner.hold(500)
    assert not runner.limits.events


@pytest.mark.parametrize("error", [KinematicsError("no pose"), ValueError("strokes must be finite")])
def test_kinematics_failure_is_a_trip_not_a_crash(error):
    runner = _runner()
    runner.start_step([1e-3, 0, 0, 0, 0, 0])
    for _ in range(200):
        runner._advance()

    def fail(strokes):
        raise error

    runner.kinematics.tick_pose = fail
    with pytest.raises(LimitViolation) as info:
        runner.tick()
    strokes = runner.daq.last_strokes
    (event,) = info.value.events
    assert event.kind is LimitKind.KINEMATICS and event.action is LimitAction.HOLD
    assert info.value.__cause__ is error
    assert runner.activity is None
    _held_at_measured(runner, strokes)
    held = list(runner.command)
    runner.hold(10)
    assert runner.command == held


def test_every_tick_fault_is_a_step_fault():
    for fault in (LimitViolation, ConvergenceTimeout, AutoBalanceTimeout, MixedModeNotConverged):
        assert issubclass(fault, StepFault)


# ---- published signals --------------------------------------------------------------------
def test_servo_error_cartesian_command_and_substep_are_published():
    runner = _runner()
    runner.start_step([2e-3, 0, 0, 0, 0, 0])
    xs = []
    for k in range(1, 300):
        runner._advance()
        assert runner.substep == k
        xs.append(runner.cartesian_command[0])
    assert 0.0 < xs[-1] < 2e-3 and np.all(np.diff(xs) > 0)      # half-sine ramp under way
    written = list(runner.command)
    runner._advance()
    np.testing.assert_allclose(runner.servo_error, np.array(written) - runner.measured[0], atol=1e-15)
    runner._drive()
    assert runner.substep == 0 and runner.cartesian_command == pytest.approx([2e-3, 0, 0, 0, 0, 0])


def test_a_step_whose_hold_means_give_no_pose_ends_in_a_trip():
    runner = _runner()
    runner.start_step([1e-3, 0, 0, 0, 0, 0])
    forward = runner.kinematics.forward

    def no_pose(*args, **kwargs):
        raise KinematicsError("no pose for the hold means")

    with pytest.raises(LimitViolation) as info:
        while runner.activity is not None:
            if runner.activity.phase == "hold":
                runner.kinematics.forward = no_pose
            runner._advance()
    runner.kinematics.forward = forward
    assert info.value.events[0].kind is LimitKind.KINEMATICS
    assert runner.activity is None and runner.last_result is None and runner.step_count == 0
