"""Fault injection into the running worker and plant processes.

Each scenario starts the real worker (``python -m control_worker``) with its
plant process, journals a step, injects one fault — a transducer reading NaN,
+Inf or frozen, a stalled actuator, a full disk under the journal, ``kill -9``
of the plant — and checks that the worker never exits, the box holds (the
plant's strokes stay put), the operator is told (an ``abort`` event, the
status), and that once the fault is cleared and reset a step runs and every
journaled step is still there, in order.

Faults are injected from outside the worker, as they would happen: through
the plant link's fault fields (:class:`worker_harness.PlantFaults`), by
lowering the worker's RLIMIT_FSIZE (writes beyond it fail with EFBIG like
writes to a full disk), and by SIGKILL. Every wait is a poll with a generous
deadline, so a loaded machine makes a scenario slower, not flaky.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from worker_harness import (
    EventLog,
    PlantFaults,
    PlantProbe,
    WorkerProcess,
    pid_alive,
    refused,
    safe_start,
    status,
    wait_status,
    wait_until,
)

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

CONFIG = {"heartbeat_timeout_s": 3.0}
SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}
LONG_RAMP = {"ramp_time_s": 4.0, "hold_time_s": 0.3, "convergence_timeout_s": 3.0}
HOLD_SPREAD_M = 5e-5          # strokes held: LVDT noise is σ 1.5 µm, a moving ramp ~1 mm/s
SETTLE_S = 1.0
SENSOR_NAMES = [f"{a} stroke" for a in ("X1", "X2", "Y1", "Z1", "Z2", "Z3")] + \
               [f"{a} force" for a in ("X1", "X2", "Y1", "Z1", "Z2", "Z3")]


@pytest.fixture
def started(tmp_path):
    """A worker with its plant, heartbeats, safe-started, one step journaled (seq 1)."""
    worker = WorkerProcess(tmp_path, CONFIG)
    opened = []
    try:
        worker.start()
        client = worker.connect()
        events = EventLog(client)
        worker.heartbeat().wait_beats(1)
        safe_start(client)
        assert run_step(client, events, [0.001, 0, 0, 0, 0, 0])["seq"] == 1
        probe = PlantProbe(worker.link)
        faults = PlantFaults(worker.link)
        opened += [probe, faults]
        yield worker, client, events, probe, faults
    finally:
        for link in opened:
            link.close()
        worker.cleanup()


def run_step(client, events: EventLog, target, settings=SHORT) -> dict:
    assert client.call("step", target=list(target), settings=settings)["started"] == "step"
    data = events.wait("step", 30.0, predicate=lambda d: not d.get("redelivered"))
    wait_status(client, lambda s: s["phase"] == "idle", 10.0, "the step's plan to end")
    return data


def start_long_step(client, target) -> None:
    assert client.call("step", target=list(target), settings=LONG_RAMP)["started"] == "step"
    wait_status(client, lambda s: s["phase"] == "ramp", 10.0, "the ramp to start")


def assert_holds(probe: PlantProbe, skip: int | None = None) -> None:
    """After settling, the plant's strokes stay put for half a second (channel
    ``skip`` is the broken one).

    Under the analog P loops alone a held piston settles ~0.1 mm from its
    command within a few hundred ms (the load-driven leakage of Fig. 5.4), and
    a broken channel may trip a second limit (its following error) 0.5 s after
    the first, re-anchoring the hold: the check starts after both.
    """
    time.sleep(SETTLE_S)
    strokes = probe.sample(0.5)["strokes"]
    keep = [j for j in range(6) if j != skip]
    spread = strokes[:, keep].max(axis=0) - strokes[:, keep].min(axis=0)
    assert np.all(spread < HOLD_SPREAD_M), f"strokes moved while holding: spread {spread} m"


def assert_nothing_lost(worker: WorkerProcess, client, steps: int) -> None:
    """The journal holds steps 1..steps, as seqs 1..steps, and nothing else."""
    st = status(client)
    assert st["journal"]["last_seq"] == steps and st["journal"]["unwritten"] == 0, st["journal"]
    records = []
    for path in sorted(worker.journal.glob("journal-*.jsonl")):
        for line in path.read_bytes().splitlines():
            records.append(json.loads(line.partition(b" ")[2]))
    assert [r["seq"] for r in records] == list(range(1, steps + 1))
    assert [r["record"]["step"] for r in records] == list(range(1, steps + 1))


def repair(faults: PlantFaults, probe: PlantProbe) -> None:
    """Clear the injected faults and wait until the plant publishes sound
    readings (the worker sees them within its next tick)."""
    faults.clear()
    first = probe.reading()[:12]
    wait_until(lambda: np.all(np.isfinite(r := probe.reading()[:12])) and np.all(r != first), 5.0,
               message="sound plant readings")
    time.sleep(0.1)


def repair_and_reset(faults: PlantFaults, probe: PlantProbe, client) -> None:
    """Clear the fault, reset until the worker accepts it, and wait for idle."""
    repair(faults, probe)
    reset_until_accepted(client)
    wait_status(client, lambda s: s["phase"] == "idle", 5.0, "idle after the reset")


def reset_until_accepted(client, timeout_s: float = 10.0) -> dict:
    """``fault_reset`` (retried while the worker still refuses it as unsafe)."""
    return wait_until(lambda: _try_reset(client), timeout_s, interval_s=0.1, message="fault_reset accepted")


def _try_reset(client):
    try:
        return client.call("fault_reset")
    except Exception:  # noqa: BLE001 - refused for now: retry
        return None


@pytest.mark.parametrize("kind, channel", [("nan", 0), ("inf", 3), ("frozen", 1), ("nan", 6), ("inf", 8)],
                         ids=["nan-X1-stroke", "inf-Z1-stroke", "frozen-X2-stroke", "nan-X1-force",
                              "inf-Y1-force"])
def test_a_broken_sensor_mid_step_holds_and_is_reported(started, kind, channel):
    worker, client, events, probe, faults = started
    start_long_step(client, [0.004, 0, 0, 0, 0, 0])
    faults.sensor(kind, channel)
    abort = events.wait("abort", 15.0)
    assert SENSOR_NAMES[channel] in abort["reason"], abort
    st = wait_status(client, lambda s: s["phase"] not in ("ramp", "converge", "hold"), 5.0, "the step to end")
    assert worker.alive and st["steps"] == 1
    assert_holds(probe, skip=channel if channel < 6 else None)

    repair_and_reset(faults, probe, client)
    assert run_step(client, events, [0.0005, 0, 0, 0, 0, 0])["seq"] == 2
    assert worker.alive
    assert_nothing_lost(worker, client, 2)


def test_a_stalled_actuator_trips_holds_and_recovers(started):
    worker, client, events, probe, faults = started
    faults.stall(0)                                           # X1 seizes
    assert client.call("step", target=[0.006, 0, 0, 0, 0, 0], settings=LONG_RAMP)["started"] == "step"
    abort = events.wait("abort", 15.0)
    assert "following-error limit on X1" in abort["reason"], abort      # the interlock, not a timeout
    wait_status(client, lambda s: s["phase"] not in ("ramp", "converge", "hold"), 5.0, "the step to end")
    assert worker.alive
    assert_holds(probe)

    repair_and_reset(faults, probe, client)
    assert run_step(client, events, [0.001, 0, 0, 0, 0, 0])["seq"] == 2
    assert_nothing_lost(worker, client, 2)


def test_a_full_disk_under_the_journal_is_a_fault_and_no_step_is_lost(started):
    worker, client, events, probe, faults = started
    segment = max(worker.journal.glob("journal-*.jsonl"))
    worker.limit_file_size(segment.stat().st_size)            # the next append meets a "full disk"
    try:
        assert client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT)["started"] == "step"
        abort = events.wait("abort", 30.0)
        assert "journal" in abort["reason"] and abort["fault"] == "fault", abort
        st = wait_status(client, lambda s: s["phase"] == "fault", 5.0, "the fault")
        assert "File too large" in st["fault_reason"], st
        assert st["journal"]["unwritten"] == 1 and st["journal"]["last_seq"] == 1, st["journal"]
        assert refused(client, "step", target=[0.0, 0, 0, 0, 0, 0]).code == "fault"
        assert_holds(probe)
        assert events.named("step") == [events.named("step")[0]]          # only seq 1 so far
        client.call("fault_reset")                            # still full: the fault returns
        wait_status(client, lambda s: s["phase"] == "fault", 10.0, "the fault to return")
    finally:
        worker.limit_file_size(None)                          # space is freed

    client.call("fault_reset")
    assert events.wait("step", 10.0, predicate=lambda d: d["seq"] == 2)["record"]["step"] == 2
    wait_status(client, lambda s: s["phase"] == "idle", 5.0, "idle after the reset")
    assert run_step(client, events, [0.0, 0, 0, 0, 0, 0])["seq"] == 3
    assert worker.alive
    assert_nothing_lost(worker, client, 3)


def test_kill9_of_the_plant_is_a_fault_and_a_restarted_plant_carries_on(started):
    worker, client, events, probe, faults = started
    plant_pid = probe.pid
    start_long_step(client, [0.004, 0, 0, 0, 0, 0])
    os.kill(plant_pid, signal.SIGKILL)
    abort = events.wait("abort", 10.0)
    assert "plant" in abort["reason"] and abort["fault"] == "fault", abort
    st = wait_status(client, lambda s: s["phase"] == "fault", 5.0, "the fault")
    assert "plant" in st["fault_reason"] and st["steps"] == 1
    assert refused(client, "fault_reset").code == "plant"     # nothing to attach to yet
    assert refused(client, "step", target=[0.0, 0, 0, 0, 0, 0]).code == "fault"
    assert worker.alive and not pid_alive(plant_pid)

    new_pid = worker.restart_plant()
    assert new_pid != plant_pid
    assert client.call("fault_reset")["phase"] == "idle"
    st = status(client)
    assert st["pressure"] == "off" and not st["balanced"]     # a new plant: a new safe start
    safe_start(client)
    assert run_step(client, events, [0.0005, 0, 0, 0, 0, 0])["seq"] == 2
    assert worker.alive
    assert_nothing_lost(worker, client, 2)
