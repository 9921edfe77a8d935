"""Limits: refused before motion, tripped within one tick during motion, recorded."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.control.ramp_hold import ConvergenceTimeout, RampHoldSettings
from control_worker.control.step_runner import ControllerStopped
from control_worker.hardware.daq import Pressure
from control_worker.limits import Band, LimitAction, LimitKind, LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

FAST = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.2)


class RecordingDaq:
    """Wraps a DAQ and keeps every tick's load-cell reading and command."""

    def __init__(self, daq):
        self._daq = daq
        self.forces: list[tuple[float, list[float]]] = []
        self.strokes: list[list[float]] = []
        self.commands: list[list[float]] = []

    def __getattr__(self, name):
        return getattr(self._daq, name)

    def read_strokes(self):
        values = self._daq.read_strokes()
        self.strokes.append(values)
        return values

    def read_forces(self):
        values = self._daq.read_forces()
        self.forces.append((self._daq.time_s, values))
        return values

    def write_commands(self, strokes):
        self.commands.append(list(strokes))
        self._daq.write_commands(strokes)


@pytest.fixture
def runner():
    r = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")), FAST)
    r.daq = RecordingDaq(r.daq)
    return r


def _assert_no_motion(runner, action):
    box = runner.daq.box
    strokes, command, ticks = list(box.actuators.strokes), list(runner.command), runner.tick_count
    with pytest.raises((LimitViolation, ValueError)) as info:
        action()
    assert runner.tick_count == ticks and runner.command == command
    assert box.actuators.strokes == strokes
    return info.value


@pytest.mark.parametrize("target, kind, channel", [
    ([0.055, 0, 0, 0, 0, 0], LimitKind.STROKE, "X1"),
    ([0.0, 0.0, 0.0, 0.0, 0.0, math.radians(3)], LimitKind.INCREMENT, "rz"),
    ([0.0, 0.015, 0.0, 0.0, 0.0, 0.0], LimitKind.INCREMENT, "y"),
])
def test_targets_beyond_limits_are_refused_before_motion(runner, target, kind, channel):
    error = _assert_no_motion(runner, lambda: runner.run_step(target))
    assert any(e.kind is kind and e.channel == channel and e.before_motion for e in error.events)
    assert list(runner.limits.events)[-len(error.events):] == error.events
    assert channel in str(error)


def test_cartesian_displacement_limit_refuses_target(runner):
    runner.limits.displacement = Band([-1e-3] * 6, [1e-3] * 6)
    error = _assert_no_motion(runner, lambda: runner.run_step([2e-3, 0, 0, 0, 0, 0]))
    (event,) = error.events
    assert (event.kind, event.channel, event.value, event.limit) == (
        LimitKind.DISPLACEMENT, "x", 2e-3, 1e-3)


@pytest.mark.parametrize("bad", [
    [math.nan, 0, 0, 0, 0, 0], [0, 0, math.inf, 0, 0, 0], [0.001] * 5, [0.001] * 7, "x", None])
def test_malformed_targets_rejected_without_motion(runner, bad):
    error = _assert_no_motion(runner, lambda: runner.run_step(bad))
    assert isinstance(error, ValueError) and "target" in str(error)


def test_actuator_force_trips_within_one_tick_and_holds(runner):
    limit = 400.0
    runner.limits.force = Band.symmetric(limit, LimitAction.HOLD)
    with pytest.raises(LimitViolation) as info:
        runner.run_step([2e-3, 0, 0, 0, 0, 0])
    event = info.value.events[0]
    assert event.kind is LimitKind.FORCE and not event.before_motion and abs(event.value) > limit
    # The first reading beyond the limit is the one that tripped.
    first = next(t for t, f in runner.daq.forces if max(map(abs, f)) > limit)
    assert event.time_s == pytest.approx(first)
    # Hold at the measured strokes: the command written at the trip is the strokes
    # read in that tick plus the balanced servo offset, the integrator that offset.
    assert runner.daq.commands[-1] == pytest.approx(
        np.array(runner.daq.strokes[-1]) + runner.balance_offset, abs=1e-12)
    assert runner.integrator.tolist() == runner.balance_offset.tolist()
    frozen = list(runner.command)
    at_trip = np.array(runner.daq.box.actuators.strokes)
    for _ in range(300):
        runner.daq.tick()
    settled = np.array(runner.daq.box.actuators.strokes)
    for _ in range(300):
        runner.daq.tick()
    assert runner.command == frozen
    # The pistons stop where they were (no ramp lag to finish: the command is
    # where they are), relaxing only by the P loop's residual under the load.
    assert np.abs(settled - at_trip).max() < 5e-5
    assert np.abs(np.array(runner.daq.box.actuators.strokes) - settled).max() < 3e-6


def test_cartesian_load_limit_trips_during_ramp(runner):
    runner.limits.load = Band([-1500.0] + [-1e6] * 5, [1500.0] + [1e6] * 5)
    with pytest.raises(LimitViolation) as info:
        runner.run_step([2e-3, 0, 0, 0, 0, 0])
    (event,) = info.value.events
    assert (event.kind, event.channel) == (LimitKind.LOAD, "x")
    assert 1500.0 < event.value < 1500.0 + 20.0       # tripped at the crossing, not after


def test_indicate_records_and_carries_on(runner):
    runner.limits.load = Band([-1500.0] + [-1e6] * 5, [1500.0] + [1e6] * 5, LimitAction.INDICATE)
    result = runner.run_step([2e-3, 0, 0, 0, 0, 0])
    assert result.converged and result.events
    assert {e.channel for e in result.events} == {"x"}
    assert all(e.action is LimitAction.INDICATE for e in result.events)


def test_stop_refuses_new_steps_until_reset(runner):
    runner.limits.force = Band.symmetric(400.0, LimitAction.STOP)
    with pytest.raises(LimitViolation):
        runner.run_step([2e-3, 0, 0, 0, 0, 0])
    runner.limits.force = Band.symmetric(4448.0)
    with pytest.raises(ControllerStopped):
        runner.run_step([0.0] * 6)
    runner.reset()
    assert runner.run_step([0.0] * 6).converged


def test_hydraulics_off_action(runner):
    runner.limits.force = Band.symmetric(400.0, LimitAction.HYDRAULICS_OFF)
    with pytest.raises(LimitViolation):
        runner.run_step([2e-3, 0, 0, 0, 0, 0])
    assert runner.daq.pressure is Pressure.OFF
    with pytest.raises(ControllerStopped):
        runner.run_step([0.0] * 6)


def test_stroke_trip_in_check_actuators():
    from control_worker.geometry import preset
    from control_worker.limits import Limits

    limits = Limits.for_geometry(preset("fifth-scale-left"))
    strokes = [0.0, 0.0, 0.0, 0.0260, 0.0, 0.0]                # Z1 beyond 98 % of 25.4 mm
    (event,) = limits.check_actuators(strokes, [0.0] * 6, None, 1.25)
    assert (event.kind, event.channel, event.value, event.time_s) == (
        LimitKind.STROKE, "Z1", 0.0260, 1.25)
    assert event.limit == pytest.approx(0.98 * 0.0254)
    (nan_event,) = limits.check_actuators([math.nan] + [0.0] * 5, [0.0] * 6, None, 2.0)
    assert (nan_event.kind, nan_event.channel) == (LimitKind.SENSOR, "X1 stroke")   # a dead channel trips too


def test_convergence_timeout_fails_clearly_and_holds():
    settings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2, tolerance_m=(1e-9,) * 6,
                                convergence_timeout_s=0.3)
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")), settings)
    with pytest.raises(ConvergenceTimeout, match="not within tolerance"):
        runner.run_step([1e-3, 0, 0, 0, 0, 0])
    held = list(runner.command)
    runner.hold(100)
    assert runner.command == held


def test_refused_without_pressure():
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="none")), FAST)
    runner.daq.set_pressure(Pressure.OFF)
    with pytest.raises(RuntimeError, match="pressure is off"):
        runner.run_step([1e-3, 0, 0, 0, 0, 0])
