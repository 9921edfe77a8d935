"""Fault injection into the simulated box: broken transducers and a stalled actuator."""

from __future__ import annotations

import math

import pytest

from control_worker.hardware.daq import Pressure
from control_worker.simulation.box import SimulatedBox


@pytest.fixture
def box():
    b = SimulatedBox()
    b.set_pressure(Pressure.HIGH)
    return b


@pytest.mark.parametrize("channel", [0, 5, 6, 11])
def test_a_transducer_reads_nan_or_inf_until_repaired(box, channel):
    read = box.read_strokes if channel < 6 else box.read_forces
    for kind, check in (("nan", math.isnan), ("inf", lambda v: v == math.inf)):
        box.inject_sensor_fault(kind, channel)
        readings = read()
        assert check(readings[channel % 6])
        assert all(math.isfinite(v) for j, v in enumerate(readings) if j != channel % 6)
    box.inject_sensor_fault("none", channel)
    assert all(math.isfinite(v) for v in read())


def test_a_frozen_transducer_repeats_its_reading(box):
    box.command([0.001] * 6)
    box.inject_sensor_fault("frozen", 2)
    first = box.read_strokes()
    for _ in range(200):
        box.advance(1e-3)
    later = box.read_strokes()
    assert later[2] == first[2]                      # frozen while the piston moved
    assert later[0] != first[0]


def test_a_stalled_actuator_does_not_move(box):
    start = list(box.actuators.strokes)
    box.stall_actuator(1)
    box.command([0.002] * 6)
    for _ in range(500):
        box.advance(1e-3)
    assert box.actuators.strokes[1] == start[1]
    assert box.actuators.strokes[0] > start[0] + 1e-3
    box.stall_actuator(None)
    for _ in range(500):
        box.advance(1e-3)
    assert box.actuators.strokes[1] > start[1] + 1e-3


@pytest.mark.parametrize("call", [lambda b: b.inject_sensor_fault("smoke", 0),
                                  lambda b: b.inject_sensor_fault("nan", 12),
                                  lambda b: b.stall_actuator(6)])
def test_invalid_fault_requests_are_refused(box, call):
    with pytest.raises(ValueError):
        call(box)
