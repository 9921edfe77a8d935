"""The step runner at its edges, on a DAQ whose pistons follow their commands exactly.

:class:`FollowingDaq` answers each written command with that stroke at the next
read, no noise, no lag, so each interlock, phase name, cap and hold can be
checked number by number. Written to kill the mutants ``make mutate`` found
surviving (docs/mutation-testing.md).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.control.auto_balance import AutoBalanceSettings, AutoBalanceTimeout
from control_worker.control.function_generator import FunctionSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import (COMMAND_SPEED_MARGIN, ControllerBusy, ControllerStopped,
                                                PressureInterlock, StepResult, StepRunner, limit_bits)
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.kinematics import Kinematics, KinematicsError
from control_worker.limits import Band, LimitAction, LimitEvent, LimitKind, Limits, LimitViolation

PERIOD_S = 1.0 / 1024        # binary-exact tick
FAST = RampHoldSettings(ramp_time_s=0.125, hold_time_s=0.0625, integrator=False)


class FollowingDaq:
    """Strokes become the command written (minus a fixed servo offset) at the next read."""

    period_s = PERIOD_S

    def __init__(self, pressure=Pressure.HIGH, offset=0.0, strokes=(0.0,) * 6):
        self.offset = offset
        self.strokes = list(strokes)
        self.dead: set[int] = set()           # channels that read NaN whatever was written
        self.forces = [0.0] * 6
        self.pressure = pressure
        self.written: list[list[float]] = []
        self.time_s = 0.0

    def read_strokes(self):
        return [math.nan if j in self.dead else s for j, s in enumerate(self.strokes)]

    def read_forces(self):
        return list(self.forces)

    def read_servo_errors(self):
        return [self.offset] * 6

    def write_commands(self, strokes_m):
        self.written.append(list(strokes_m))
        self.strokes = [c - self.offset for c in strokes_m]

    def set_pressure(self, state):
        self.pressure = Pressure(state)

    def tick(self):
        self.time_s += self.period_s
        return self.time_s


def _runner(pressure=Pressure.HIGH, offset=0.0, strokes=(0.0,) * 6, **limits) -> StepRunner:
    geometry = preset("fifth-scale-left")
    bands = Limits.for_geometry(geometry)
    for name, band in limits.items():
        setattr(bands, name, band)
    return StepRunner(FollowingDaq(pressure, offset, strokes), Kinematics(geometry), bands, FAST)


# ---- what is published ------------------------------------------------------------------------
def test_limit_bits_follow_the_kind_order():
    def event(kind):
        return LimitEvent(kind, "X1", 1.0, 0.5, LimitAction.HOLD, 0.0, False)

    assert limit_bits([]) == 0
    assert limit_bits([event(LimitKind.STROKE)]) == 1
    assert limit_bits([event(LimitKind.FORCE), event(LimitKind.COMMAND)]) == 2 | 256
    assert limit_bits([event(LimitKind.LOAD), event(LimitKind.LOAD)]) == 8


def test_step_result_record():
    result = StepResult(step=2, target=np.array([1e-3, 0, 0, 0, 0, 0]), target_strokes=np.full(6, 2e-3),
                        measured=np.array([9e-4, 0, 0, 0, 0, 1e-5]), loads=np.full(6, 5.0),
                        strokes=np.full(6, 1.9e-3), forces=np.full(6, 7.0), commands=np.full(6, 2.1e-3),
                        iterations=4, converged=False, convergence_time_s=0.5, duration_s=3.5)
    assert result.error == pytest.approx([1e-4, 0, 0, 0, 0, -1e-5])
    assert result.events == []
    d = result.to_dict()
    assert d["error"] == pytest.approx([1e-4, 0, 0, 0, 0, -1e-5])
    assert {k: d[k] for k in ("step", "iterations", "converged", "convergence_time_s", "duration_s", "events")} == {
        "step": 2, "iterations": 4, "converged": False, "convergence_time_s": 0.5, "duration_s": 3.5, "events": []}
    assert (d["target"], d["measured"], d["loads"]) == ([1e-3, 0, 0, 0, 0, 0], [9e-4, 0, 0, 0, 0, 1e-5], [5.0] * 6)
    assert (d["target_strokes"], d["strokes"], d["forces"], d["commands"]) == (
        [2e-3] * 6, [1.9e-3] * 6, [7.0] * 6, [2.1e-3] * 6)


def test_phase_names():
    runner = _runner()
    assert runner.phase == "idle"
    runner.stopped = True
    assert runner.phase == "stopped"
    runner.reset()
    assert runner.phase == "idle" and not runner.stopped
    runner.limits.kinematics_fault(0.0)                   # a latched trip refuses motion
    assert runner.phase == "stopped"
    runner.reset()
    runner.start_stroke_step([1e-3] * 6)
    assert runner.phase == "ramp"


# ---- start-up and the interlocks -------------------------------------------------------------------
def test_start_adopts_what_the_daq_outputs_and_writes_nothing():
    runner = _runner(offset=1e-4, strokes=(1e-3,) * 6)
    assert runner.daq.written == [] and runner.tick_count == 0
    assert runner.command == pytest.approx([1.1e-3] * 6, abs=1e-18)
    assert runner.integrator == pytest.approx([1e-4] * 6, abs=1e-18)
    assert runner.balance_offset == pytest.approx([1e-4] * 6, abs=1e-18)
    strokes, forces, pose, loads = runner.measured
    assert (strokes, forces, loads) == ([1e-3] * 6, [0.0] * 6, [0.0] * 6)
    assert pose == pytest.approx(runner.kinematics.forward([1e-3] * 6).tolist(), abs=1e-15)
    runner = _runner(offset=1e-4)
    assert runner.servo_error == [1e-4] * 6 and runner.balanced
    assert not _runner(pressure=Pressure.OFF).balanced
    assert runner.max_command_step_m == pytest.approx([0.05 * PERIOD_S * COMMAND_SPEED_MARGIN] * 6, rel=1e-15)


def test_pressure_needs_a_balance_only_when_switched_on_from_off():
    runner = _runner(pressure=Pressure.OFF)
    with pytest.raises(PressureInterlock, match="not auto-balanced"):
        runner.set_pressure(Pressure.LOW)
    runner.set_pressure(Pressure.OFF)                     # off always works
    pressurised = _runner()
    pressurised.balanced = False                          # a box found pressurised: low ↔ high allowed
    pressurised.set_pressure(Pressure.LOW)
    assert pressurised.daq.pressure is Pressure.LOW
    pressurised.set_pressure(Pressure.OFF)
    assert pressurised.daq.pressure is Pressure.OFF and not pressurised.balanced
    with pytest.raises(ValueError):
        pressurised.set_pressure("medium")


def test_auto_balance_runs_only_with_pressure_off_and_then_allows_pressure():
    runner = _runner()
    with pytest.raises(PressureInterlock, match="^auto-balance runs with hydraulic pressure off$"):
        runner.start_auto_balance()
    off = _runner(pressure=Pressure.OFF)
    off.auto_balance(AutoBalanceSettings())
    assert off.balanced and off.activity is None and off.substep == 0
    off.set_pressure(Pressure.HIGH)
    assert off.daq.pressure is Pressure.HIGH


def test_motion_is_refused_while_stopped_latched_unpressurised_or_busy():
    runner = _runner()
    runner.stopped = True
    with pytest.raises(ControllerStopped, match="a limit stopped the controller"):
        runner.start_stroke_step([1e-3] * 6)
    runner.reset()
    (event,) = runner.limits.kinematics_fault(0.0)
    with pytest.raises(ControllerStopped, match="latched; reset before the next step: " + event.describe()[:20]):
        runner.start_step([0.0] * 6)
    runner.reset()
    runner.start_stroke_step([1e-3] * 6)
    for start in (lambda: runner.start_stroke_step([0.0] * 6), lambda: runner.hold(1),
                  lambda: runner.set_kinematics(runner.kinematics), lambda: runner.start_auto_balance()):
        with pytest.raises(ControllerBusy, match=r"busy \(ramp\); cancel it first"):
            start()
    unpressurised = _runner(pressure=Pressure.OFF)
    unpressurised.balanced = True
    with pytest.raises(RuntimeError, match="pressure is off"):
        unpressurised.start_stroke_step([1e-3] * 6)


def test_a_function_generator_must_start_at_its_centre():
    runner = _runner()
    with pytest.raises(ValueError, match="starts at its centre"):
        runner.start_function(FunctionSettings(space="actuator", amplitude=[1e-3] * 6, frequency_hz=1.0,
                                               offset=[0, 0, 0, 0, 0, 1e-3]))
    assert runner.activity is None


# ---- ticks -------------------------------------------------------------------------------------------
def test_hold_ticks_the_clock_and_keeps_the_command():
    runner = _runner(offset=1e-4)
    runner.hold(8)
    assert runner.tick_count == 8 and runner.time_s == 8 * PERIOD_S
    assert runner.daq.written == [[1e-4] * 6] * 8 and runner.substep == 0


def test_a_step_counts_its_substeps_and_ends_on_its_target():
    runner = _runner()
    runner.hold(512)                                          # the step starts at 0.5 s
    runner.start_stroke_step([1e-3] * 6)
    for k in range(1, 4):
        runner._advance()
        assert runner.substep == k
    runner._drive()
    result = runner.last_result
    assert runner.substep == 0 and runner.activity is None and runner.step_count == 1 == result.step
    assert result.strokes == pytest.approx([1e-3] * 6, abs=1e-8) and result.converged   # one tick behind
    assert result.duration_s == pytest.approx(FAST.ramp_time_s + FAST.hold_time_s, abs=2 * PERIOD_S)
    assert runner.target_strokes.tolist() == [1e-3] * 6


def test_cancel_holds_at_the_measured_strokes_and_retargets_there():
    runner = _runner(offset=1e-4)
    runner.start_stroke_step([2e-3] * 6)
    for _ in range(64):                                     # half the ramp
        runner._advance()
    measured = list(runner.measured[0])
    runner.cancel()
    assert runner.activity is None and runner.substep == 0 and runner.phase == "idle"
    held = [s + 1e-4 for s in measured]                     # the strokes + the balanced offset
    assert runner.command == pytest.approx(held, abs=1e-15)
    assert runner.target_strokes == pytest.approx(np.array(measured), abs=1e-15)
    np.testing.assert_array_equal(runner.integrator, runner.balance_offset)
    assert runner.daq.written[-1] == pytest.approx(held, abs=1e-15)   # written at once
    runner.hold(4)
    assert runner.daq.written[-1] == pytest.approx(held, abs=1e-15)
    runner.cancel()                                         # nothing to cancel: nothing changes
    assert runner.command == pytest.approx(held, abs=1e-15)


@pytest.mark.parametrize("action, stopped, pressure", [
    (LimitAction.HOLD, False, Pressure.HIGH), (LimitAction.STOP, True, Pressure.HIGH),
    (LimitAction.HYDRAULICS_OFF, True, Pressure.OFF),
])
def test_a_trip_holds_at_the_measured_strokes_and_acts(action, stopped, pressure):
    runner = _runner(offset=1e-4, force=Band.symmetric(1000.0, action))
    runner.start_stroke_step([2e-3] * 6)
    for _ in range(32):
        runner._advance()
    measured = runner.daq.read_strokes()
    runner.daq.forces = [0.0, 0.0, 1500.0, 0.0, 0.0, 0.0]
    with pytest.raises(LimitViolation, match="actuator-force limit on Y1"):
        runner.tick()
    assert runner.activity is None and runner.substep == 0
    assert runner.stopped is stopped and runner.daq.pressure is pressure
    assert runner.command == pytest.approx([s + 1e-4 for s in measured], abs=1e-15)
    assert runner.daq.written[-1] == runner.command
    assert runner.integrator.tolist() == [1e-4] * 6
    assert runner.target_strokes == pytest.approx(measured, abs=1e-15)
    assert runner.limit_bits == 2


def test_an_indicate_trip_is_recorded_in_the_step_and_the_step_goes_on():
    runner = _runner(force=Band.symmetric(1000.0, LimitAction.INDICATE))
    runner.start_stroke_step([1e-3] * 6)
    runner._advance()
    runner.daq.forces = [1500.0] + [0.0] * 5
    runner._advance()
    assert runner.activity is not None and runner.limit_bits == 2
    runner.daq.forces = [0.0] * 6
    runner._drive()
    (event,) = runner.last_result.events
    assert (event.kind, event.channel, event.action) == (LimitKind.FORCE, "X1", LimitAction.INDICATE)
    assert runner.limit_bits == 0


def test_a_dead_stroke_keeps_its_command_when_the_box_holds():
    runner = _runner(offset=1e-4)
    runner.start_stroke_step([2e-3] * 6)
    for _ in range(32):
        runner._advance()
    before = list(runner.command)
    runner.daq.dead = {0}
    measured = runner.daq.read_strokes()
    with pytest.raises(LimitViolation, match="X1 stroke"):
        runner.tick()
    assert runner.command[0] == before[0]
    assert runner.command[1:] == pytest.approx([s + 1e-4 for s in measured[1:]], abs=1e-15)
    ticks = runner.tick_count
    for k in range(1, 4):                                   # latched: holds quietly, writes the hold
        runner.tick()
        assert runner.tick_count == ticks + k and runner.daq.written[-1] == runner.command


def test_a_trip_or_a_cancel_while_balancing_keeps_the_target_and_takes_the_offset():
    strokes = (1e-3, 2e-3, -1e-3, 5e-4, 0.0, 3e-3)
    for end in ("trip", "cancel"):
        runner = _runner(pressure=Pressure.OFF, offset=1e-4, strokes=strokes)
        runner.start_auto_balance(AutoBalanceSettings())
        for _ in range(4):
            runner._advance()
        if end == "trip":
            runner.daq.dead = {3}
            with pytest.raises(LimitViolation, match="Z1 stroke"):
                runner.tick()
        else:
            runner.cancel()
        assert runner.activity is None and not runner.balanced
        assert runner.target_strokes.tolist() == list(strokes)
        assert runner.integrator == pytest.approx(np.array(runner.command) - np.array(strokes), abs=1e-15)


def test_new_kinematics_retarget_the_pose_without_moving():
    runner = _runner(strokes=(1e-3,) * 6)
    written = len(runner.daq.written)
    shifted = Kinematics(preset("fifth-scale-left"), (0.0, 0.0, 0.1))
    runner.set_kinematics(shifted)
    assert runner.kinematics is shifted and len(runner.daq.written) == written
    assert runner.target_pose == pytest.approx(shifted.forward(runner.target_strokes), abs=1e-12)
    assert runner.target_strokes.tolist() == [1e-3] * 6


def test_bad_stroke_targets_are_refused_by_name():
    runner = _runner()
    with pytest.raises(ValueError, match="target strokes must have 6 values"):
        runner.start_stroke_step([1e-3] * 5)
    with pytest.raises(ValueError, match="target must have 6 values"):
        runner.start_step([1e-3] * 7)
    assert runner.activity is None


def test_an_actuator_path_beyond_the_strokes_is_refused_at_the_present_time():
    runner = _runner()
    runner.hold(8)
    with pytest.raises(LimitViolation) as info:
        runner.start_function(FunctionSettings(space="actuator", amplitude=[0.0, 0.0, 0.03, 0.0, 0.0, 0.0],
                                               frequency_hz=1.0))
    assert {e.channel for e in info.value.events} == {"Y1"}
    assert all(e.time_s == 8 * PERIOD_S and e.before_motion for e in info.value.events)
    assert runner.activity is None


def test_the_cartesian_command_moves_from_the_start_pose_to_the_target():
    runner = _runner()
    runner.run_step([1e-3, 0.0, 0.0, 0.0, 0.0, 0.0])
    start = runner.target_pose.copy()
    runner.start_step([1e-3, 2e-3, 0.0, 0.0, 0.0, 0.0])
    assert runner.cartesian_command == pytest.approx(start.tolist(), abs=1e-15)
    for _ in range(64):                                       # half the ramp: fraction 1/2
        runner._advance()
    fraction = runner.activity.step.ramp_fraction
    assert 0.4 < fraction < 0.6
    assert runner.cartesian_command == pytest.approx(
        (start + fraction * (np.array([1e-3, 2e-3, 0, 0, 0, 0]) - start)).tolist(), abs=1e-12)


def test_a_cartesian_function_ends_with_its_centre_as_target():
    runner = _runner()
    runner.run_step([0.0, 0.0, 1e-3, 0.0, 0.0, 0.0])
    runner.run_function(FunctionSettings(space="cartesian", amplitude=[1e-3, 0, 0, 0, 0, 0], frequency_hz=4.0))
    assert runner.activity is None
    assert runner.target_pose == pytest.approx([0.0, 0.0, 1e-3, 0.0, 0.0, 0.0], abs=1e-9)
    assert runner.target_strokes == pytest.approx(runner.kinematics.inverse(runner.target_pose), abs=1e-15)


def test_a_refused_step_names_every_latched_trip_and_the_time():
    runner = _runner()
    runner.hold(16)
    runner.limits.kinematics_fault(runner.time_s)
    runner.limits.check_commands([1.0] + [0.0] * 5, runner.time_s)
    first, second = runner.limits.latched
    with pytest.raises(ControllerStopped) as info:
        runner.start_step([0.0] * 6)
    assert str(info.value).endswith(first.describe() + "; " + second.describe())
    runner.reset()
    runner.limits.check_commands([0.0] * 6, runner.time_s)
    with pytest.raises(LimitViolation) as info:
        runner.start_step([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert info.value.events and all(e.time_s == 16 * PERIOD_S for e in info.value.events)


def test_a_balance_that_does_not_settle_times_out_and_holds():
    runner = _runner(pressure=Pressure.OFF, offset=2e-4)      # the servo error never moves
    with pytest.raises(AutoBalanceTimeout,
                       match=r"^servo errors not within 0\.1000 mm after 0\.0625 s; pressure stays refused$"):
        runner.auto_balance(AutoBalanceSettings(window_m=1e-4, timeout_s=0.0625))
    assert runner.activity is None and not runner.balanced
    assert runner.daq.written[-1] == runner.command
    with pytest.raises(PressureInterlock):
        runner.set_pressure(Pressure.LOW)


def test_an_activity_target_with_no_pose_is_a_kinematics_trip():
    runner = _runner(offset=1e-4)
    runner.start_stroke_step([1e-3] * 6)
    for _ in range(16):
        runner._advance()

    def no_pose(*args):
        raise KinematicsError("no strokes for this target")

    runner.activity.update = no_pose
    measured = runner.daq.read_strokes()
    with pytest.raises(LimitViolation) as info:
        runner.tick()
    (event,) = info.value.events
    assert event.kind is LimitKind.KINEMATICS and isinstance(info.value.__cause__, KinematicsError)
    assert runner.activity is None
    assert runner.command == pytest.approx([s + 1e-4 for s in measured], abs=1e-15)
