"""The safety authority's state across restarts, in process (virtual clock).

A restart is played by abandoning a worker without its clean shutdown (its
channel, segments and journal released, its state file left marked running)
and building another on the same journal directory and the same DAQ, which
outlives it as the plant outlives a killed worker.
"""

from __future__ import annotations

import json
import uuid

import numpy as np
import pytest
from safety_fuzzer import abandon
from worker_harness import run_ticks, virtual_worker

from control_worker.hardware.daq import Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.simulation.box import SimulatedBox
from control_worker.worker import safety as safety_module
from control_worker.worker.config import WorkerConfig
from control_worker.worker.errors import CommandError
from control_worker.worker.safety import STATE_FILE
from control_worker.worker.service import Worker

CONFIG = WorkerConfig(heartbeat_timeout_s=0)


def _restart(tmp_path, daq, config: WorkerConfig = CONFIG) -> Worker:
    return Worker(config, str(tmp_path / "w.sock"), f"lbcb-test-{uuid.uuid4().hex[:8]}", tmp_path / "journal",
                  clock="virtual", daq=daq)


@pytest.fixture
def ready(tmp_path):
    worker = virtual_worker(tmp_path, CONFIG)
    yield worker
    try:
        worker.close()
    except Exception:  # noqa: BLE001 - abandoned by the test
        pass


def test_a_clean_shutdown_leaves_a_state_marked_not_running_and_a_clean_start(tmp_path, ready):
    daq = ready.daq
    ready.close()
    state = json.loads((tmp_path / "journal" / STATE_FILE).read_text())
    assert state["running"] is False and state["estop"] is False and state["limits"]["events"] == []
    again = _restart(tmp_path, daq)
    try:
        assert again.phase == "idle" and again._status({})["restarted"]["unclean"] is False
    finally:
        again.close()


def test_an_unclean_exit_restarts_holding_at_low_pressure_until_reset(tmp_path, ready):
    daq = ready.daq
    assert daq.pressure is Pressure.HIGH
    abandon(ready)
    again = _restart(tmp_path, daq)
    try:
        status = again._status({})
        assert status["phase"] == "fault" and "did not shut down cleanly" in status["fault_reason"]
        assert status["restarted"]["unclean"] is True and daq.pressure is Pressure.LOW
        with pytest.raises(CommandError, match="reset the fault first"):
            again._step({"target": [0.001, 0, 0, 0, 0, 0]})
        with pytest.raises(CommandError):
            again._pressure({"state": "high"})
        again._fault_reset({})
        again._pressure({"state": "high"})
        assert again._step({"target": [0.001, 0, 0, 0, 0, 0]})["started"] == "step"
    finally:
        again.close()


def test_restart_pressure_off_switches_the_pressure_off(tmp_path, ready):
    daq = ready.daq
    abandon(ready)
    again = _restart(tmp_path, daq, CONFIG.model_copy(update={"restart_pressure": "off"}))
    try:
        assert daq.pressure is Pressure.OFF and again.phase == "fault"
    finally:
        again.close()


def test_an_estop_and_a_latched_trip_survive_the_restart(tmp_path, ready):
    runner = ready.runner
    # a trip: a stroke reading beyond its band latches (the injected LVDT fault of the box)
    ready.daq.box.inject_sensor_fault("nan", 3)
    run_ticks(ready, 5)
    assert runner.limits.latched
    ready.daq.box.inject_sensor_fault("none", 3)
    ready._on_estop(None)
    run_ticks(ready, 5)
    daq = ready.daq
    abandon(ready)
    again = _restart(tmp_path, daq)
    try:
        status = again._status({})
        assert status["phase"] == "e-stop" and status["fault"] == "e-stop" and daq.pressure is Pressure.OFF
        assert any("sensor" in text for text in status["restarted"]["latched"])
        assert again.runner.limits.latched
        again._fault_reset({})                          # pressure is off: the reset is accepted
        assert not again.runner.limits.latched and again.phase == "idle"
        with pytest.raises(Exception, match="auto-balance"):
            again._pressure({"state": "low"})           # after an e-stop: a new safe start
    finally:
        again.close()


def test_a_damaged_state_file_is_taken_for_an_unclean_exit(tmp_path, ready):
    daq = ready.daq
    ready.close()
    (tmp_path / "journal" / STATE_FILE).write_text("{not json")
    again = _restart(tmp_path, daq)
    try:
        restarted = again._status({})["restarted"]
        assert restarted["unclean"] is True and "damaged" in restarted["reason"] and again.phase == "fault"
    finally:
        again.close()


def test_a_safety_state_that_cannot_be_written_is_a_fault(ready, monkeypatch):
    def full_disk(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(safety_module.os, "replace", full_disk)
    ready.daq.box.inject_sensor_fault("nan", 0)         # a trip: the state changes, the write fails
    run_ticks(ready, 3)
    assert ready.phase == "fault" and "safety state cannot be written" in ready.fault_reason


def test_a_wound_up_command_found_at_a_restart_is_not_adopted(tmp_path, ready):
    daq = ready.daq
    strokes = np.array(daq.read_strokes())
    daq.write_commands((strokes + [2e-3, 0, 0, 0, 0, 0]).tolist())     # 2 mm ahead of X1's piston
    abandon(ready)
    again = _restart(tmp_path, daq)
    try:
        command = np.array(again.runner.command)
        assert abs(command[0] - daq.read_strokes()[0]) < 1e-4, command[0] - strokes[0]
    finally:
        again.close()


def test_the_simulated_daq_lets_an_estop_win_over_a_pressure_rise_of_the_same_period():
    daq = SimulatedDaq(SimulatedBox(CONFIG.hardware))
    daq.set_pressure(Pressure.LOW)
    daq.emergency_stop()
    daq.set_pressure(Pressure.HIGH)                     # the same period: the e-stop wins
    assert daq.pressure is Pressure.OFF
    daq.tick()
    daq.set_pressure(Pressure.LOW)                      # a later period: a new request
    assert daq.pressure is Pressure.LOW


def test_a_new_configuration_does_not_clear_a_latched_trip(ready):
    ready.daq.box.inject_sensor_fault("nan", 3)
    run_ticks(ready, 5)
    ready.daq.box.inject_sensor_fault("none", 3)
    run_ticks(ready, 5)
    latched = [e.describe() for e in ready.runner.limits.latched]
    assert latched and ready.phase == "stopped"
    ready._load_config({"config": {"heartbeat_timeout_s": 0, "ramp_hold": {"ramp_time_s": 1.0}}})
    assert [e.describe() for e in ready.runner.limits.latched] == latched and ready.phase == "stopped"
    with pytest.raises(CommandError, match="limit trip is latched"):
        ready._step({"target": [0.001, 0, 0, 0, 0, 0]})
