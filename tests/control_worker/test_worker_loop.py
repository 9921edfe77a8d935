"""The worker's loop in this process, tick by tick, on the virtual clock.

What a command sees at the start of a tick (``status`` is answered before the
tick's control work) must agree with what the worker will accept: a plan with
several requests (a mixed-mode step's ramps, a playlist's steps) never shows
"idle" between two of them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import Worker
from control_worker.worker.shared_state import SharedStateReader
from worker_harness import run_ticks, virtual_worker

SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}
# The RC pier's stiffness as an operator would enter it (N/m, N·m/rad): mixed mode needs one.
ENTERED = {"initial_stiffness": np.diag([7.5e6, 7.5e6, 2.3e7, 2.3e5, 2.3e5, 4.9e4]).tolist()}


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path, WorkerConfig(heartbeat_timeout_s=0, mixed_mode=ENTERED))
    yield w
    w.close()


def _run_plan(worker: Worker, max_ticks: int = 60_000) -> list[str]:
    """Tick until the plan ends; the phase a request would see before each tick."""
    seen = []
    for _ in range(max_ticks):
        if worker.plan is None:
            return seen
        phase = worker._status({})["phase"]
        seen.append(phase)
        assert phase != "idle", f"idle while the {worker.plan_name} plan runs, after {len(seen)} ticks"
        worker._tick(worker.clock.wait()[0])
    raise AssertionError("the plan did not end")


def test_a_mixed_step_is_never_idle_between_its_ramps(worker):
    worker._step({"target": [0.001, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"], "settings": SHORT})
    seen = _run_plan(worker)
    assert {"mixed-iteration"} <= set(seen)
    assert worker._status({})["phase"] == "idle"
    # and idle means free: the next step is accepted at once
    assert worker._step({"target": [0.0, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"],
                         "settings": SHORT})["started"] == "mixed"


def test_a_playlist_is_never_idle_between_its_steps(worker):
    worker._playlist({"targets": [{"target": [x, 0, 0, 0, 0, 0]} for x in (0.0005, 0.0)]})
    seen = _run_plan(worker)
    assert {"ramp", "hold"} <= set(seen)
    assert worker.runner.step_count == 2
    assert worker._status({})["phase"] == "idle"


def test_servo_error_cartesian_command_substep_and_iteration_are_published(worker):
    """Four signals were declared in shared memory and always zero."""
    reader = SharedStateReader.attach(worker.shm.name)
    try:
        worker._step({"target": [0.001, 0.0, 1500.0, 0.0, 0.0, 0.0], "load_axes": ["z"], "settings": SHORT})
        seen = {"substep": 0, "iteration": 0, "servo_error": 0.0, "cartesian_command": 0.0}
        while worker.plan is not None:
            worker._tick(worker.clock.wait()[0])
            snap = reader.snapshot()
            seen["substep"] = max(seen["substep"], int(snap["substep"]))
            seen["iteration"] = max(seen["iteration"], int(snap["iteration"]))
            seen["servo_error"] = max(seen["servo_error"], float(np.abs(snap["servo_error"][0]).max()))
            seen["cartesian_command"] = max(seen["cartesian_command"], float(snap["cartesian_command"][0][0]))
            assert snap["servo_error"][0] == pytest.approx(worker.runner.servo_error, abs=1e-15)
        assert seen["substep"] > 100                        # ticks into a ramp (0.3 s at 1 kHz)
        assert seen["iteration"] >= 1                       # the load axis needed iterative ramps
        journaled = worker._journaler
        for _ in range(500):
            if journaled.unwritten == 0 and worker.journal.last_seq == 1:
                break
            journaled.join(0.01)
        assert worker.journal.unacknowledged()[0]["record"]["iterations"] == seen["iteration"]
        assert seen["servo_error"] > 1e-6                   # pistons lag a moving command
        assert seen["cartesian_command"] == pytest.approx(0.001, abs=1e-6)   # x ramped to its target
        snap = reader.snapshot()
        assert int(snap["iteration"]) == 0 and int(snap["substep"]) == 0      # idle again
    finally:
        reader.close()


# ---- playlist files: only names in the data folder's playlists/ ----------------------------------
@pytest.mark.parametrize("name", ["/etc/passwd", "../journal/acked", "..", ".hidden", "a/b.json", "x" * 300])
def test_a_playlist_file_is_a_plain_name_in_the_playlists_folder(worker, name):
    with pytest.raises(ValueError, match="plain name|at most 200"):
        worker._playlist({"file": name})
    assert worker.plan is None


def test_a_playlist_file_in_the_playlists_folder_runs(worker):
    worker.playlist_dir.mkdir(parents=True, exist_ok=True)
    (worker.playlist_dir / "two-steps.json").write_text(json.dumps([[0.0005, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]))
    assert worker._playlist({"file": "two-steps.json"})["started"] == "playlist"
    _run_plan(worker)
    assert worker.runner.step_count == 2


def test_a_playlist_file_too_long_is_refused(worker):
    worker.playlist_dir.mkdir(parents=True, exist_ok=True)
    (worker.playlist_dir / "long.json").write_text(json.dumps([[0.0] * 6] * 10_001))
    with pytest.raises(ValueError, match="at most 10000 targets"):
        worker._playlist({"file": "long.json"})
    assert worker.plan is None


# ---- attach_specimen: the specimen's zero is the pose it is bolted on at ------------------------
@pytest.fixture
def detached(tmp_path):
    from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

    config = WorkerConfig(heartbeat_timeout_s=0,
                          box=SimulatedBoxConfig(specimen=SpecimenModel(kind="rc-pier", attached=False),
                                                 initial_strokes_m=(1e-3, 1e-3, -0.5e-3, 0.8e-3, 0.0, 0.5e-3)))
    w = virtual_worker(tmp_path, config, ready=False)
    yield w
    w.close()


def test_attach_specimen_with_pressure_off_zeroes_it_at_the_pose_now(detached):
    run_ticks(detached, 10)
    result = detached._attach_specimen({})
    assert result["attached"] and result["time_s"] >= 0
    np.testing.assert_allclose(result["strokes"], detached.runner.measured[0])
    run_ticks(detached, 200)
    assert max(abs(f) for f in detached.runner.measured[1]) < 30.0       # no load: sensor noise only (σ 2 N)
    with pytest.raises(RuntimeError, match="already attached"):
        detached._attach_specimen({})


def test_attach_specimen_is_refused_under_pressure_or_busy(detached):
    detached.runner.auto_balance()
    detached.runner.set_pressure("low")
    with pytest.raises(Exception, match="pressure off"):
        detached._attach_specimen({})
    detached.runner.set_pressure("off")
    detached.runner.start_auto_balance()
    with pytest.raises(Exception, match="busy"):
        detached._attach_specimen({})


def test_a_started_plan_names_its_tick_and_an_early_end_is_counted(worker):
    """What a remote step waits on (``backend/services/remote_control.py``): the start's
    tick, after which a published snapshot shows the plan, and the count of plans ended
    early, which a completed step leaves alone and a cancel does not."""
    reader = SharedStateReader.attach(worker.shm.name)
    try:
        worker._tick(worker.clock.wait()[0])           # the loop's clock, as in the worker process
        started = worker._step({"target": [0.0005, 0, 0, 0, 0, 0], "settings": SHORT})
        assert started["time"] == worker.runner.time_s and started["interruptions"] == 0
        worker._tick(worker.clock.wait()[0])
        snap = reader.snapshot()
        assert snap["time"] >= started["time"] and snap["phase"] != 0      # 0: idle
        _run_plan(worker)
        assert worker._status({})["interruptions"] == 0                    # ended at its end
        started = worker._step({"target": [0.0, 0, 0, 0, 0, 0], "settings": SHORT})
        worker._tick(worker.clock.wait()[0])
        worker._cancel({})
        assert worker._status({})["interruptions"] == started["interruptions"] + 1
        worker._tick(worker.clock.wait()[0])
        assert reader.snapshot()["interruptions"] == started["interruptions"] + 1   # published too
        worker._cancel({})                                                 # nothing running: not counted
        assert worker._status({})["interruptions"] == started["interruptions"] + 1
    finally:
        reader.close()


def test_the_state_segment_exists_before_anyone_can_reach_the_worker(tmp_path, monkeypatch):
    """A client that reached the socket (``ping`` answered) attaches to the segment at once:
    the segment came second, and a loaded machine let a client in between."""
    from control_worker.worker import service

    found = []

    class Channel(service.CommandChannel):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            try:                                  # the socket listens: would a client find the state?
                found.append(SharedStateReader.attach(name).close() is None)
            except FileNotFoundError:
                found.append(False)

    monkeypatch.setattr(service, "CommandChannel", Channel)
    name = f"lbcb-test-order-{tmp_path.name[-8:]}"
    worker = Worker(WorkerConfig(heartbeat_timeout_s=0), str(tmp_path / "w.sock"), name, tmp_path / "journal",
                    clock="virtual")
    worker.close()
    assert found == [True]
