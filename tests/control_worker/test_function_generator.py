"""Function generator: waveforms, motion on the simulated box, limits checked first."""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.control.function_generator import FunctionGenerator, FunctionSettings, waveform
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.limits import LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

ONE = (1.0, 0, 0, 0, 0, 0)


@pytest.mark.parametrize("shape, t, expected", [
    ("sine", 0.25, 1.0), ("sine", 0.75, -1.0), ("triangle", 0.25, 1.0), ("triangle", 0.5, 0.0),
    ("triangle", 0.875, -0.5), ("square", 0.1, 1.0), ("square", 0.6, -1.0), ("ramp", 0.5, 0.5),
])
def test_waveforms_at_known_phases(shape, t, expected):
    settings = FunctionSettings(shape=shape, amplitude=ONE, frequency_hz=1.0, cycles=2)
    assert waveform(settings, 0.0) == 0.0                         # every motion starts where it is
    assert waveform(settings, t) == pytest.approx(expected, abs=1e-12)


def test_sweep_chirps_between_its_frequencies():
    settings = FunctionSettings(shape="sweep", amplitude=ONE, frequency_hz=0.5, end_frequency_hz=1.5,
                                cycles=4)
    assert settings.duration_s == pytest.approx(4.0)               # 4 cycles at the mean 1 Hz
    # Phase 2π(f0 t + ½ k t²) with k = 1/4 Hz/s: at t = 2 s the phase is 2π·1.5 -> sin = 0.
    assert waveform(settings, 2.0) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="end_frequency_hz"):
        FunctionSettings(shape="sweep", amplitude=ONE, frequency_hz=0.5, cycles=1)


def test_generator_returns_to_the_centre_when_done():
    settings = FunctionSettings(amplitude=(0.002, 0, 0, 0, 0, 0), frequency_hz=1.0, cycles=1.5)
    generator = FunctionGenerator(settings, [0.01] * 6, start_time_s=5.0)
    assert generator.value(5.25)[0] == pytest.approx(0.012)
    assert not generator.finished(6.0) and generator.finished(6.5)
    assert generator.value(7.0) == [0.01] * 6


@pytest.fixture
def runner():
    return start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")),
                     RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2))


def test_cartesian_sine_moves_the_platform_and_ends_at_the_centre(runner):
    peaks, centre = [], runner.target_pose.copy()
    runner.start_function(FunctionSettings(amplitude=(0.001, 0, 0, 0, 0, 0), frequency_hz=0.5, cycles=1))
    while runner.activity is not None:
        runner._advance()
        peaks.append(runner.measured[2][0])
    # A 0.5 Hz sine under the proportional loop: the platform follows with some sag.
    assert 0.0008 < max(peaks) < 0.00105 and -0.00105 < min(peaks) < -0.0008
    assert len(peaks) == pytest.approx(2000, abs=2)                # 2 s at 1 kHz
    np.testing.assert_allclose(runner.target_pose, centre, atol=1e-12)   # back at the centre


def test_path_beyond_the_limits_is_refused_before_motion(runner):
    command = list(runner.command)
    with pytest.raises(LimitViolation, match="actuator-stroke"):
        runner.run_function(FunctionSettings(space="actuator", amplitude=(0.06, 0, 0, 0, 0, 0),
                                             frequency_hz=0.5, cycles=1))
    assert runner.command == command and runner.activity is None


def test_offset_must_be_reached_first(runner):
    with pytest.raises(ValueError, match="offset"):
        runner.start_function(FunctionSettings(amplitude=ONE, frequency_hz=1.0, offset=(0.001,) + (0,) * 5))


def test_actuator_space_triangle(runner):
    start, highest = np.array(runner.target_strokes), -1.0
    runner.start_function(FunctionSettings(shape="triangle", space="actuator",
                                           amplitude=(0.0005, 0.0005, 0, 0, 0, 0), frequency_hz=1.0, cycles=1))
    while runner.activity is not None:
        runner._advance()
        highest = max(highest, runner.measured[0][0] - start[0])
    assert 0.0004 < highest < 0.00055                              # X1 reached the triangle's peak
    np.testing.assert_allclose(runner.target_strokes, start, atol=1e-12)


def test_envelope_holds_the_corners_and_one_period():
    settings = FunctionSettings(amplitude=(0.002, -0.001, 0, 0, 0, 0), frequency_hz=2.0, cycles=4000)
    points = np.array(FunctionGenerator(settings, [0.01] * 6, start_time_s=0.0).envelope(200))
    corners, period = points[:4], points[4:]
    assert {tuple(np.round(c[:2] - 0.01, 6)) for c in corners} == {
        (0.002, 0.001), (0.002, -0.001), (-0.002, 0.001), (-0.002, -0.001)}
    assert len(period) == 200                                      # one period, not per cycle
    assert period[:, 0].max() == pytest.approx(0.012) and period[:, 0].min() == pytest.approx(0.008)
    np.testing.assert_array_equal(points[:, 2:], 0.01)             # axes that do not move stay put


@pytest.mark.parametrize("shape", ["sine", "sweep"])
def test_many_cycles_beyond_the_limits_are_refused(runner, shape):
    # 4000 samples of a 4000-cycle motion all land at phase 0: the path check
    # must not alias. ±200 mm in x is far beyond the ±50 mm X strokes.
    settings = FunctionSettings(shape=shape, amplitude=(0.2, 0, 0, 0, 0, 0), frequency_hz=1.0,
                                end_frequency_hz=2.0 if shape == "sweep" else None, cycles=4000)
    strokes, ticks = list(runner.daq.box.actuators.strokes), runner.tick_count
    with pytest.raises(LimitViolation, match="actuator-stroke"):
        runner.start_function(settings)
    assert runner.activity is None and runner.tick_count == ticks
    assert runner.daq.box.actuators.strokes == strokes


# ---- speed: a motion the box cannot follow is refused before motion ----------------------------
def _refused(runner, **settings) -> str:
    """The refusal of a too-fast function; nothing moved, nothing ticked."""
    command, ticks = list(runner.command), runner.tick_count
    with pytest.raises(ValueError) as refused:
        runner.start_function(FunctionSettings(**settings))
    assert runner.activity is None and runner.command == command and runner.tick_count == ticks
    return str(refused.value)


def _accepted(runner, **settings) -> None:
    runner.start_function(FunctionSettings(**settings))
    assert runner.activity is not None
    runner.cancel()


def test_a_sine_faster_than_the_rated_speed_is_refused_with_what_can_be_followed(runner):
    """10 Hz ±10 mm on X1 asks 2π·10·10 = 628 mm/s of a 50 mm/s actuator; the per-tick
    cap used to turn it into a −1.09..+1.82 mm wobble that ended "done". A function
    may ask 90 % of the rated speed: ±0.716 mm at 10 Hz, or 0.716 Hz at ±10 mm."""
    message = _refused(runner, space="actuator", amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=10.0)
    assert message.startswith("function too fast for X1: 628 mm/s peak, rated 50 mm/s")
    assert "at 10 Hz the largest amplitude is X1 ±0.716 mm" in message
    assert "at X1 ±10 mm the highest frequency is 0.716 Hz" in message
    _accepted(runner, space="actuator", amplitude=(0.000716, 0, 0, 0, 0, 0), frequency_hz=10.0)
    _accepted(runner, space="actuator", amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=0.716)
    _refused(runner, space="actuator", amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=0.72)


def test_a_cartesian_function_is_checked_on_each_actuators_stroke(runner):
    """x ±10 mm at 10 Hz through the kinematics: X1 and X2 carry it. The frequency the
    message names is accepted, the next one up refused."""
    message = _refused(runner, amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=10.0)
    assert message.startswith("function too fast for X") and "also too fast: X" in message
    highest = float(message.split("the highest frequency is ")[1].split(" Hz")[0])
    assert 0.6 < highest < 0.8
    _accepted(runner, amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=highest)
    _refused(runner, amplitude=(0.01, 0, 0, 0, 0, 0), frequency_hz=highest * 1.01)
    largest = float(message.split("the largest amplitude is x ±")[1].split(" mm")[0]) * 1e-3
    _accepted(runner, amplitude=(largest, 0, 0, 0, 0, 0), frequency_hz=10.0)
    # A rotation's speed reaches the actuators through their lever arms.
    message = _refused(runner, amplitude=(0, 0, 0, 0, 0, 0.05), frequency_hz=2.0)
    assert "rz ±50 mrad" in message


@pytest.mark.parametrize("shape, frequency_hz, speed", [
    ("triangle", 2.5, 4 * 2.5 * 5.0),      # 4fA
    ("sine", 1.5, 2 * np.pi * 1.5 * 5.0),  # 2πfA
])
def test_each_waveform_has_its_own_peak_speed(runner, shape, frequency_hz, speed):
    message = _refused(runner, shape=shape, space="actuator", amplitude=(0, 0, 0.005, 0, 0, 0),
                       frequency_hz=frequency_hz)
    assert message.startswith("function too fast for Y1: ")
    asked = float(message.split("Y1: ")[1].split(" mm/s peak")[0])
    assert asked == pytest.approx(speed, rel=2e-3)                   # 3 significant digits
    _accepted(runner, shape=shape, space="actuator", amplitude=(0, 0, 0.005, 0, 0, 0),
              frequency_hz=frequency_hz * 0.85)


def test_a_sweep_is_checked_at_its_fastest_end(runner):
    for start, end in ((0.1, 2.0), (2.0, 0.1)):          # 2π·2·5 = 63 mm/s at the 2 Hz end
        message = _refused(runner, shape="sweep", space="actuator", amplitude=(0.005, 0, 0, 0, 0, 0),
                           frequency_hz=start, end_frequency_hz=end, cycles=4)
        assert "the sweep may run from" in message
    _accepted(runner, shape="sweep", space="actuator", amplitude=(0.005, 0, 0, 0, 0, 0),
              frequency_hz=0.1, end_frequency_hz=1.4, cycles=4)


def test_a_square_wave_is_refused_unless_its_edges_fit_in_a_tick(runner):
    """The generator's square wave is a true step: the pistons follow it only at their
    rated speed, so it is refused unless an edge (2A) is within one tick at 90 % of it:
    45 µm at 1 kHz and 50 mm/s."""
    message = _refused(runner, shape="square", space="actuator", amplitude=(0.001, 0, 0, 0, 0, 0),
                       frequency_hz=0.1)
    assert "a square wave's edges are steps, here of 2 mm in one 1 ms tick (2000 mm/s)" in message
    assert "followed only as fast as the rated speed allows" in message
    assert "At any frequency the largest amplitude is X1 ±0.0225 mm" in message
    _accepted(runner, shape="square", space="actuator", amplitude=(2.2e-5, 0, 0, 0, 0, 0), frequency_hz=0.1)


def test_a_ramp_falls_back_in_a_step_and_is_refused(runner):
    message = _refused(runner, shape="ramp", space="actuator", amplitude=(0.001, 0, 0, 0, 0, 0),
                       frequency_hz=0.1, cycles=3)
    assert "falls back from its peak to its start in a step each period, here of 1 mm" in message


def test_a_motion_that_ends_off_its_centre_is_refused(runner):
    """1.25 cycles of a sine end at its peak: the return to the centre is a step."""
    message = _refused(runner, space="actuator", amplitude=(0.002, 0, 0, 0, 0, 0), frequency_hz=0.2,
                       cycles=1.25)
    assert "ends off its centre (after 1.25 cycles) and returns to it in a step, here of 2 mm" in message
    _accepted(runner, space="actuator", amplitude=(0.002, 0, 0, 0, 0, 0), frequency_hz=0.2, cycles=1.5)


def test_the_limits_are_checked_before_the_speed(runner):
    with pytest.raises(LimitViolation, match="actuator-stroke"):
        runner.start_function(FunctionSettings(space="actuator", amplitude=(0.06, 0, 0, 0, 0, 0),
                                               frequency_hz=10.0))


def test_demand_peak_speeds_and_steps():
    settings = FunctionSettings(shape="square", space="actuator", amplitude=(0.002, -0.001, 0, 0, 0, 0),
                                frequency_hz=1.0, cycles=2)
    demand = FunctionGenerator(settings, [0.0] * 6, 0.0).demand(np.asarray)
    assert demand.speed_m_s == (0.0,) * 6
    assert demand.step_m[:3] == pytest.approx((0.004, 0.002, 0.0))
    assert demand.step_kind[:3] == ("edge", "edge", None)
    sine = FunctionGenerator(settings.model_copy(update={"shape": "sine"}), [0.0] * 6, 0.0).demand(np.asarray)
    assert sine.speed_m_s[:2] == pytest.approx((2 * np.pi * 0.002, 2 * np.pi * 0.001), rel=1e-5)
    assert max(sine.step_m) < 1e-12                                  # whole cycles: ends at the centre
