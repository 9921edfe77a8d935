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
