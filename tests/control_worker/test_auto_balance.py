"""Auto-balance safe start (report §5.4.1): pressure refused until balanced, and
no jump when pressure comes on, wherever the platform rested."""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.control.auto_balance import AutoBalanceSettings, AutoBalanceTimeout
from control_worker.control.step_runner import PressureInterlock, StepRunner
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.kinematics import Kinematics
from control_worker.limits import Limits
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

# A platform left skewed by up to 2 mm of stroke, as the original's fake mode did.
SKEW_M = (2.0e-3, -1.5e-3, 1.0e-3, -0.8e-3, 0.6e-3, 1.2e-3)


def _runner(skew=SKEW_M) -> StepRunner:
    box = SimulatedBox(SimulatedBoxConfig(initial_strokes_m=skew, specimen=SpecimenModel(kind="none")))
    geometry = preset("fifth-scale-left")
    return StepRunner(SimulatedDaq(box), Kinematics(geometry), Limits.for_geometry(geometry))


def _pressurise_and_watch(runner, set_pressure) -> float:
    """Largest translation of the true platform (m) while pressure comes up."""
    box = runner.daq.box
    start = box.pose.copy()
    worst = 0.0
    for state in (Pressure.LOW, Pressure.HIGH):
        set_pressure(state)
        for _ in range(1000):
            runner.daq.tick()
            worst = max(worst, float(np.abs(box.pose[:3] - start[:3]).max()))
    return worst


def test_pressure_refused_before_balance():
    runner = _runner()
    for state in (Pressure.LOW, Pressure.HIGH):
        with pytest.raises(PressureInterlock, match="auto-balance"):
            runner.set_pressure(state)
    assert runner.daq.pressure is Pressure.OFF
    runner.set_pressure(Pressure.OFF)            # switching off is always allowed


def test_starting_the_controller_writes_nothing():
    runner = _runner()
    assert runner.daq.box.actuators.commands == [0.0] * 6     # the DAC's power-up output
    assert runner.command == pytest.approx([0.0] * 6, abs=1e-5)


def test_skewed_start_does_not_jump_after_balance():
    runner = _runner()
    runner.auto_balance()
    assert runner.balanced
    motion = _pressurise_and_watch(runner, runner.set_pressure)
    assert motion < 0.05e-3                      # the required bound
    # The residual is the valve null: |null|/Kp = 0.004/800 = 5 µm at most.
    assert motion < 8e-6


def test_without_balance_the_platform_jumps():
    # The interlock bypassed (straight to the DAQ): the actuators run to the
    # power-up command at zero stroke — the pulse the safe start prevents.
    runner = _runner()
    motion = _pressurise_and_watch(runner, runner.daq.set_pressure)
    assert motion > 1e-3


def test_balanced_servo_error_from_valve_balancing_removes_the_null_drift():
    box_config = SimulatedBoxConfig(initial_strokes_m=SKEW_M, specimen=SpecimenModel(kind="none"))
    model = box_config.actuators
    balanced = tuple(-n / model.proportional_gain_per_m for n in model.null_offset)
    runner = _runner()
    runner.auto_balance(AutoBalanceSettings(balanced_servo_error_m=balanced))
    assert _pressurise_and_watch(runner, runner.set_pressure) < 1.5e-6


def test_first_step_after_balance_starts_smoothly():
    runner = _runner()
    runner.auto_balance()
    runner.set_pressure(Pressure.HIGH)
    runner.hold(500)
    before = list(runner.command)
    runner.run_step(runner.target_pose)           # a zero-length step
    assert np.abs(np.array(runner.command) - before).max() < 5e-5


def test_balance_timeout_keeps_pressure_refused():
    runner = _runner()
    with pytest.raises(AutoBalanceTimeout, match="pressure stays refused"):
        runner.auto_balance(AutoBalanceSettings(window_m=1e-12, timeout_s=0.5))
    assert not runner.balanced
    with pytest.raises(PressureInterlock):
        runner.set_pressure(Pressure.LOW)


def test_pressure_off_requires_a_new_balance():
    runner = _runner()
    runner.auto_balance()
    runner.set_pressure(Pressure.LOW)
    runner.set_pressure(Pressure.OFF)
    with pytest.raises(PressureInterlock):
        runner.set_pressure(Pressure.LOW)
    runner.auto_balance()
    runner.set_pressure(Pressure.LOW)
    with pytest.raises(PressureInterlock, match="pressure off"):
        runner.auto_balance()                    # balancing needs the pistons locked
