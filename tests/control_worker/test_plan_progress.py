"""What the worker's ``status`` says of the running plan, for the control page's
progress: a playlist's row k of N, the stiffness probe's ramp k of N, a calibration
pass's stop k of N, a function generator's cycle k of N and the seconds left; nothing once the plan ended or was
cancelled. And what the page compares a step with: the measured pose, the servo
tolerance and J_k at the measured pose."""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.calibration.sensitivity import default_paths
from control_worker.geometry import preset
from control_worker.simulation.config import SimulatedBoxConfig
from control_worker.worker.config import WorkerConfig
from control_worker.worker.plans import PROBE_RAMPS
from worker_harness import run_ticks, virtual_worker

SHORT = {"ramp_time_s": 0.2, "hold_time_s": 0.1}


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path)
    yield w
    w.close()


def _progress_seen(worker, key, max_ticks: int = 200_000) -> list:
    """``key(status["plan"])`` at every tick until the plan ends, without repeats."""
    seen = []
    for _ in range(max_ticks):
        plan = worker._status({})["plan"]
        if plan is None:
            return seen
        value = key(plan)
        if not seen or seen[-1] != value:
            seen.append(value)
        run_ticks(worker, 1)
    raise AssertionError("the plan did not end")


def test_a_playlist_reports_each_row_of_its_count_and_the_step_counter_advances(worker):
    targets = [{"target": [1e-4 * k, 0, 0, 0, 0, 0]} for k in (1, 2, 3)]
    steps = worker._status({})["steps"]
    worker._playlist({"targets": targets})
    rows = _progress_seen(worker, lambda plan: (plan["name"], plan["progress"], worker.runner.step_count))
    assert [(name, progress["index"], progress["count"], progress["of"]) for name, progress, _ in rows
            if progress] == [("playlist", k, 3, "row") for k in (1, 2, 3)]
    assert [count for _, _, count in rows] == [steps, steps + 1, steps + 2]     # one step per row
    status = worker._status({})
    assert status["plan"] is None and status["steps"] == steps + 3


def test_the_stiffness_probe_reports_probe_k_of_its_ramps(worker):
    worker._measure_stiffness({"ramp": {**SHORT, "tolerance_m": [3e-6] * 6}})
    probes = _progress_seen(worker, lambda plan: plan["progress"]["index"])
    assert probes == list(range(1, PROBE_RAMPS + 1))
    assert worker._stiffness_status({})["measurement"]["iterations"] >= 1


def test_a_function_reports_its_cycle_and_time_left_and_a_cancel_clears_it(worker):
    worker._function({"shape": "sine", "space": "cartesian", "amplitude": [5e-4, 0, 0, 0, 0, 0],
                      "frequency_hz": 2.0, "cycles": 3})
    run_ticks(worker, 10)
    first = worker._status({})["plan"]
    assert first["name"] == "function" and first["function"]["cycles"] == 3
    assert first["function"]["cycle"] == 1 and 1.4 < first["function"]["time_left_s"] <= 1.5
    while worker._status({})["plan"]["function"]["time_left_s"] > first["function"]["time_left_s"] - 0.6:
        run_ticks(worker, 1)
    assert worker._status({})["plan"]["function"]["cycle"] == 2           # 0.6 s on, at 2 Hz
    while worker._status({})["plan"]["function"]["time_left_s"] > 0.2:
        run_ticks(worker, 1)
    assert worker._status({})["plan"]["function"]["cycle"] == 3
    worker._cancel({})
    assert worker._status({})["plan"] is None


def test_the_status_carries_the_measured_pose_the_tolerance_and_the_jacobian_there(worker):
    status = worker._status({})
    assert status["servo_tolerance_m"] == list(worker.config.ramp_hold.tolerance_m)
    pose = np.array(status["measured_pose"])
    jacobian = np.array(status["jacobian"])
    assert jacobian.shape == (6, 6)
    assert np.allclose(jacobian, worker.runner.kinematics.jacobian(pose))
    # J_k turns a small pose increment into the stroke increments the kinematics give
    du = np.array([1e-4, 0, 0, 0, 0, 2e-4])
    dl = worker.runner.kinematics.inverse(pose + du) - worker.runner.kinematics.inverse(pose)
    assert np.allclose(jacobian @ du, dl, atol=1e-7)


def test_a_calibration_reports_each_stop_of_its_pass(tmp_path):
    paths = (0.2 * default_paths(preset("fifth-scale-left"))).tolist()
    config = WorkerConfig(heartbeat_timeout_s=0, box=SimulatedBoxConfig(specimen={"kind": "none"}))
    worker = virtual_worker(tmp_path, config)
    try:
        worker._calibrate({"paths_m": paths, "samples": 5, "max_iterations": 1, "instrument": "import",
                           "step": {"ramp_time_s": 0.2, "hold_time_s": 0.02}})
        stops = _progress_seen(worker, lambda plan: plan["progress"] and (plan["progress"]["index"],
                                                                          plan["progress"]["count"],
                                                                          plan["progress"]["of"]))
        count = 2 * len(paths) + 1                  # zero, then each path and back to zero
        assert [s for s in stops if s] == [(k, count, "stop") for k in range(1, count + 1)]
    finally:
        worker.close()
