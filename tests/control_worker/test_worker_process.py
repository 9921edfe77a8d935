"""The control worker as a process: socket commands, shared memory, journal, crash recovery.

Every test starts the real worker (``python -m control_worker``) with its own
socket, shared-memory and plant-link names, drives it with ``WorkerClient``,
watches it through ``SharedStateReader`` and, independently of the worker,
through the plant link (the simulated box's own process, which outlives the
worker as real hydraulics outlive the controller). Finalizers kill the worker
and the plant and unlink whatever is left in ``/dev/shm``.

Timing: the simulated box runs in real time, so the tests poll the worker's
status and events with generous deadlines instead of sleeping fixed times; the
short ramp-hold settings below keep a step to about a second. Settling is
waited for on the plant's own clock (a loaded machine runs fewer plant ticks per
wall second). The wall-clock figures themselves (e-stop latency, the virtual
clock's speed-up) are asserted at their targets in ``@pytest.mark.timing`` tests,
which ``make test`` runs in a step of their own; the main run bounds the e-stop
latency at ``ESTOP_LOADED_BOUND_S``.

Three tests guard bugs found and fixed here: an e-stop left the actuators
"balanced"; a target refused by the limits was answered with success; a step
after a hold mid-ramp started from the previous target.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from worker_harness import (
    SHM_DIR,
    EventLog,
    PlantProbe,
    WorkerProcess,
    pid_alive,
    pose_of,
    refused,
    safe_start,
    shutdown,
    status,
    wait_status,
    wait_until,
)

from control_worker.simulation.config import ActuatorModel

from control_worker.worker.client import WorkerError
from control_worker.worker.journal import StepJournal
from control_worker.worker.service import PHASE_CODES
from control_worker.worker.shared_state import SharedStateReader

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}
POSE_TOL_M = 5e-5                      # 0.05 mm: a converged step (strokes within 10-20 µm)
ROBUST = {"heartbeat_timeout_s": 3.0}  # heartbeats every 0.2 s: 15 missed before a trip
ESTOP_TARGET_S = 0.1                   # e-stop to plant pressure off (typically ~1 ms)
ESTOP_LOADED_BOUND_S = 10 * ESTOP_TARGET_S   # the main run's bound: a loaded 2-core machine


@pytest.fixture
def make_worker(tmp_path):
    """Factory of WorkerProcess objects; every one is torn down after the test."""
    made: list[WorkerProcess] = []

    def make(config: dict | None = ROBUST, **kwargs) -> WorkerProcess:
        directory = tmp_path / f"w{len(made)}"
        directory.mkdir()
        worker = WorkerProcess(directory, config, **kwargs)
        made.append(worker)
        return worker

    yield make
    for worker in made:
        worker.cleanup()


def start_ready(worker: WorkerProcess, balance: bool = True):
    """Start the worker, connect, start heartbeats, optionally auto-balance and pressurise."""
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    beat = worker.heartbeat()
    beat.wait_beats(1)
    if balance:
        safe_start(client)
    return client, events, beat


def run_step(client, events: EventLog, target, settings=SHORT, timeout_s: float = 30.0) -> dict:
    """One ramp-hold step to ``target`` (m, rad); its ``step`` event data."""
    started = client.call("step", target=list(target), settings=settings)
    assert started["started"] == "step"
    data = events.wait("step", timeout_s, predicate=lambda d: not d.get("redelivered"))
    wait_status(client, lambda s: s["phase"] == "idle", 10.0, "the step's plan to end")
    return data


def start_refused(client, events: EventLog, method: str, **params) -> str:
    """A motion the worker must not start: the refusal's text.

    A refusal found when the plan's first request starts (limits, pressure off)
    is at present answered with ``started`` and reported by an ``abort`` event
    (see test_move_beyond_limits_is_answered_with_an_error); either form counts
    here, as long as nothing runs afterwards.
    """
    try:
        result = client.call(method, **params)
    except WorkerError as exc:
        return str(exc)
    reason = events.wait("abort", 5.0)["reason"]
    assert result["phase"] == "idle", result
    assert status(client)["phase"] == "idle"
    return reason


def segment_lines(journal_dir: Path) -> list[dict]:
    """Every entry of every journal segment on disk, parsed from the documented format."""
    entries = []
    for path in sorted(journal_dir.glob("journal-*.jsonl")):
        for line in path.read_bytes().splitlines():
            crc, _, payload = line.partition(b" ")
            assert crc == b"%08x" % zlib.crc32(payload), f"{path.name}: bad line {line[:60]!r}"
            entries.append(json.loads(payload))
    return entries


def wait_plant_time(probe: PlantProbe, seconds: float, timeout_s: float = 30.0) -> None:
    """Wait until the plant's own clock has advanced ``seconds`` (its ticks, not wall time)."""
    start = probe.reading()[19]
    wait_until(lambda: probe.reading()[19] >= start + seconds, timeout_s,
               message=f"{seconds} s of plant time")


def wait_mid_ramp(client, probe: PlantProbe, axis: int, past_m: float, timeout_s: float = 20.0):
    """Wait until the running step is ramping and the platform has passed ``past_m`` on ``axis``."""
    def moving():
        x = pose_of(probe.strokes())[axis]
        return x if x > past_m else None

    value = wait_until(moving, timeout_s, interval_s=0.005, message=f"axis {axis} beyond {past_m} m")
    assert status(client)["phase"] == "ramp"
    return value


# ---- 1. normal operation ------------------------------------------------------------------------
def test_steps_shared_memory_and_journal(make_worker):
    worker = make_worker()
    client, events, _beat = start_ready(worker)
    reader = SharedStateReader.attach(worker.shm)
    try:
        targets = [[0.002, 0, 0, 0, 0, 0], [0.002, 0.001, 0, 0, 0, 0], [0.0, 0.001, 0, 0, 0, 0]]
        seqs = []
        for k, target in enumerate(targets, 1):
            data = run_step(client, events, target)
            record = data["record"]
            seqs.append(data["seq"])
            assert record["kind"] == "step" and record["step"] == k
            # on the real-time clock the step's wall-clock time is its duration (a tick or two apart)
            assert record["wall_s"] == pytest.approx(record["duration_s"], abs=0.05)
            assert record["target"] == pytest.approx(target, abs=1e-12)
            assert np.allclose(record["measured"][:3], target[:3], atol=POSE_TOL_M), record["measured"]
            # the worker's live state agrees: holding at the target, idle, pressure high
            snap = reader.snapshot()
            assert snap["step"] == k
            assert snap["phase"] == PHASE_CODES["idle"]
            assert int(snap["pressure_state"][0]) == 2
            measured = snap["measured_displacement"][0]
            assert np.allclose(measured[:3], target[:3], atol=POSE_TOL_M), measured
            assert np.allclose(measured[3:], 0.0, atol=5e-4), measured     # rotations < 0.03°
            assert np.allclose(snap["cartesian_target"][0], target, atol=1e-9)
        assert seqs == [1, 2, 3]

        # the ring: one row per tick, time strictly increasing, ending now
        samples = reader.last(3000)
        assert len(samples.rows) == 3000
        ring = reader.unpack(samples.rows)
        times = ring["time"]
        assert np.all(np.diff(times) > 0)
        # ~1 kHz: a late tick re-anchors (a longer gap), none comes early; 10x for a loaded machine
        assert 0.5e-3 < float(np.median(np.diff(times))) < 10e-3
        assert abs(times[-1] - reader.snapshot()["time"]) < 1.0
        assert np.allclose(ring["measured_displacement"][-100:, 0, :3], targets[-1][:3], atol=POSE_TOL_M)
        assert reader.writer_alive()

        # acknowledgements are durable and reported
        assert client.call("ack", up_to=2) == {"acked_seq": 2}
        assert status(client)["journal"] == {"last_seq": 3, "acked_seq": 2, "unwritten": 0, "failure": ""}
        assert refused(client, "ack", up_to=7).code            # beyond the last record
        assert refused(client, "ack", up_to=1).code            # acknowledgements never go back
        assert status(client)["journal"] == {"last_seq": 3, "acked_seq": 2, "unwritten": 0, "failure": ""}
    finally:
        reader.close()

    assert shutdown(worker, client) == 0

    on_disk = segment_lines(worker.journal)
    assert [e["seq"] for e in on_disk] == [1, 2, 3]
    assert [e["record"]["target"] for e in on_disk] == targets
    with StepJournal(worker.journal) as journal:
        assert (journal.last_seq, journal.acked_seq) == (3, 2)
        assert [e["seq"] for e in journal.unacknowledged()] == [3]


# ---- 2. kill -9 mid-step, restart ------------------------------------------------------------------
def test_kill9_mid_step_plant_holds_and_restart_resumes(make_worker):
    worker = make_worker()
    client, events, _beat = start_ready(worker)
    probe = PlantProbe(worker.link)
    plant_pid = probe.pid
    assert pid_alive(plant_pid) and plant_pid != worker.pid
    before_kill = {}
    for target in ([0.001, 0, 0, 0, 0, 0], [0.001, 0.001, 0, 0, 0, 0], [0.0, 0.001, 0, 0, 0, 0]):
        data = run_step(client, events, target)
        before_kill[data["seq"]] = data["record"]
    assert sorted(before_kill) == [1, 2, 3]
    client.call("ack", up_to=1)

    # a slow step (2.5 s ramp, 4 mm in x), killed a third of the way
    client.call("step", target=[0.004, 0.001, 0, 0, 0, 0], settings={"ramp_time_s": 2.5, "hold_time_s": 0.3})
    wait_mid_ramp(client, probe, 0, 1.0e-3)
    ramp_from = probe.reading()
    wait_plant_time(probe, 0.05)
    ramp_to = probe.reading()
    speed = np.abs(ramp_to[0:6] - ramp_from[0:6]).max() / (ramp_to[19] - ramp_from[19])
    assert worker.kill(signal.SIGKILL) == -signal.SIGKILL
    worker.drop_connections()

    # The plant keeps running and holds the last command. Its P loop still closes
    # the lag it had behind the ramp (v/(Kp·v_max) = 2.5 mm/s / 40 /s ≈ 0.06 mm,
    # time constant 25 ms), so look from 0.25 s of plant time (10 time constants) after
    # the kill: then only LVDT noise is left (σ 1.5 µm, ~10 µm peak to peak over 250 reads).
    # 0.03 mm is three times that; the ramp was moving ~1.2 mm per 0.5 s.
    wait_plant_time(probe, 0.25)
    beat_before = probe.heartbeat
    held = probe.sample(0.5)
    assert probe.heartbeat > beat_before + 25, "the plant stopped running"     # ~500 at 1 kHz
    assert pid_alive(plant_pid)
    assert np.all(held["commands"] == held["commands"][0]), "someone wrote commands after the kill"
    spread = held["strokes"].max(axis=0) - held["strokes"].min(axis=0)
    assert spread.max() < 3e-5, f"strokes moved {spread} m while the worker was dead"
    assert speed * 0.5 > 10 * spread.max(), f"the ramp was not moving ({speed} m/s)"
    assert probe.pressure_code() == 2
    held_pose = pose_of(held["strokes"].mean(axis=0))
    assert 0.5e-3 < held_pose[0] < 3.5e-3, f"not stopped mid-ramp: x = {held_pose[0]}"
    held_strokes = held["strokes"].mean(axis=0)
    held_command = held["commands"][0]

    # restart on the same socket, state segment, journal and plant link
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    redelivered = [events.wait("step", 10.0) for _ in range(2)]
    assert [d["seq"] for d in redelivered] == [2, 3]
    assert all(d["redelivered"] is True for d in redelivered)
    assert [d["record"] for d in redelivered] == [before_kill[2], before_kill[3]]   # intact
    time.sleep(0.5)
    assert [d["seq"] for d in events.named("step")] == [2, 3], "redelivered more than once"

    assert worker.plant_pids == {plant_pid}, "the restarted worker started another plant"
    # after an unclean exit the new worker comes up holding, pressure lowered to low, and says why
    st = status(client)
    assert st["pressure"] == "low" and st["balanced"] and st["phase"] == "fault", st
    assert "restarted holding" in st["fault_reason"] and st["restarted"]["unclean"] is True
    assert events.wait("restarted", 5.0)["unclean"] is True
    assert st["journal"] == {"last_seq": 3, "acked_seq": 1, "unwritten": 0, "failure": ""}
    # it adopted the command the plant held (the pistons followed it), so the box stays
    assert np.allclose(st["command"], held_command, atol=1e-5), (st["command"], held_command)
    wait_status(client, lambda s: s["timing"]["ticks"] > 300, 10.0, "the new worker to tick")
    after = probe.sample(0.3)
    assert np.allclose(after["commands"].mean(axis=0), held_command, atol=1e-5)
    # Low pressure carries the loaded pier with a larger P-loop residual: the pistons give
    # ~0.1-0.25 mm toward less load (measured), and then hold.
    moved = np.abs(after["strokes"].mean(axis=0) - held_strokes)
    assert moved.max() < 5e-4, f"the restart moved the strokes by {moved} m"
    settled = probe.sample(0.3)["strokes"].mean(axis=0)
    assert np.abs(settled - after["strokes"].mean(axis=0)).max() < 3e-5, "the box did not hold at low pressure"

    # nothing moves before the operator's reset; motion also needs heartbeats again
    assert refused(client, "step", target=[0.001, 0.001, 0, 0, 0, 0], settings=SHORT).code == "fault"
    assert client.call("fault_reset")["phase"] == "idle"
    assert client.call("pressure", state="high") == {"pressure": "high"}
    assert refused(client, "step", target=[0.001, 0.001, 0, 0, 0, 0], settings=SHORT).code == "watchdog"
    beat = worker.heartbeat()
    beat.wait_beats(1)
    data = run_step(client, events, [0.001, 0.001, 0, 0, 0, 0])
    assert data["seq"] == 4 and "redelivered" not in data
    assert np.allclose(data["record"]["measured"][:3], [0.001, 0.001, 0], atol=POSE_TOL_M)
    assert client.call("ack", up_to=4) == {"acked_seq": 4}

    # a fresh connection now has nothing to redeliver
    late = EventLog(worker.connect())
    time.sleep(0.5)
    assert late.named("step") == []

    assert shutdown(worker, client) == 0
    probe.close()
    assert [e["seq"] for e in segment_lines(worker.journal)] == [1, 2, 3, 4]
    with StepJournal(worker.journal) as journal:
        assert (journal.last_seq, journal.acked_seq) == (4, 4)
        assert journal.unacknowledged() == []


# ---- 3. watchdog --------------------------------------------------------------------------------
WATCHDOG_TIMEOUT_S = 2.0   # heartbeats every 0.2 s: a loaded machine's late beat does not trip it


def test_watchdog_holds_when_heartbeats_stop(make_worker):
    worker = make_worker({"heartbeat_timeout_s": WATCHDOG_TIMEOUT_S})
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    # no heartbeat yet: nothing moves (checked before anything else, even pressure)
    assert refused(client, "step", target=[0.001, 0, 0, 0, 0, 0]).code == "watchdog"
    beat = worker.heartbeat()
    beat.wait_beats(2)
    safe_start(client)
    reader = SharedStateReader.attach(worker.shm)
    probe = PlantProbe(worker.link)
    try:
        # 4 mm over 6 s: paused at 0.8 mm, held ~1.3 mm further on, well short of the target
        client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings={"ramp_time_s": 6.0, "hold_time_s": 0.3})
        wait_mid_ramp(client, probe, 0, 0.8e-3)
        beat.pause()
        events.wait("watchdog", 10.0, predicate=lambda d: d["holding"] is True)
        # CLOCK_MONOTONIC is system-wide: the worker got the last beat after it was sent
        # (a lower bound: a loaded machine can only make the hold later)
        silent_s = time.monotonic() - beat.last_sent
        assert silent_s >= WATCHDOG_TIMEOUT_S - 0.01, \
            f"held after {silent_s} s of silence, the timeout is {WATCHDOG_TIMEOUT_S} s"
        abort = events.wait("abort", 5.0)
        assert "heartbeat" in abort["reason"]
        st = status(client)
        assert st["phase"] == "watchdog-hold" and st["watchdog_holding"] is True
        assert reader.snapshot()["phase"] == PHASE_CODES["watchdog-hold"]

        # the platform stops ramping: the pose is constant (noise: a few µm), short of the target
        wait_plant_time(probe, 0.25)                       # the P loop closes its ramp lag (25 ms τ)
        poses = []
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            poses.append(reader.snapshot()["measured_displacement"][0])
            time.sleep(0.005)
        poses = np.array(poses)
        spread = poses.max(axis=0) - poses.min(axis=0)
        assert spread[:3].max() < 2e-5, f"the pose moved {spread[:3]} m while holding"
        assert poses[:, 0].mean() < 3.5e-3, "the step went on to its target"
        assert reader.snapshot()["phase"] == PHASE_CODES["watchdog-hold"]

        for method, params in (("step", {"target": [0.001, 0, 0, 0, 0, 0]}),
                               ("move", {"pose": [0.001, 0, 0, 0, 0, 0]}),
                               ("jog", {"actuator": "X1", "delta_m": 1e-4}),
                               ("playlist", {"targets": [{"target": [0.001, 0, 0, 0, 0, 0]}]}),
                               ("function", {"amplitude": [1e-4, 0, 0, 0, 0, 0], "frequency_hz": 1.0})):
            assert refused(client, method, **params).code == "watchdog", method
        assert status(client)["phase"] == "watchdog-hold"

        # heartbeats resume: the hold ends and motion is allowed again
        beat.resume()
        events.wait("watchdog", 10.0, predicate=lambda d: d["holding"] is False)
        st = wait_status(client, lambda s: not s["watchdog_holding"], 5.0)
        assert st["phase"] == "idle" and not st["fault"]
        data = run_step(client, events, [0.001, 0, 0, 0, 0, 0])
        assert np.allclose(data["record"]["measured"][:3], [0.001, 0, 0], atol=POSE_TOL_M)
        assert data["seq"] == 1                       # the held step was never journalled
    finally:
        reader.close()
        probe.close()


# ---- 4. e-stop ----------------------------------------------------------------------------------
def estop_mid_ramp(client, probe: PlantProbe) -> float:
    """E-stop a running 3 mm step mid-ramp; seconds from the request to the plant's pressure off."""
    client.call("step", target=[0.003, 0, 0, 0, 0, 0], settings={"ramp_time_s": 2.0, "hold_time_s": 0.3})
    wait_mid_ramp(client, probe, 0, 0.5e-3)
    sent = time.monotonic()
    assert client.call("estop") == {"estop": True}
    wait_until(lambda: probe.pressure_code() == 0, 10.0, interval_s=0.0002, message="plant pressure off")
    return time.monotonic() - sent


@pytest.mark.timing
def test_estop_latency_meets_its_target(make_worker):
    worker = make_worker()
    client, _events, _beat = start_ready(worker)
    probe = PlantProbe(worker.link)
    try:
        # typically ~1 ms (one plant tick after the reading thread acts)
        latency_s = estop_mid_ramp(client, probe)
        assert latency_s < ESTOP_TARGET_S, f"pressure off {latency_s * 1e3:.1f} ms after the e-stop"
    finally:
        probe.close()


def test_estop_drops_pressure_at_once_and_latches(make_worker):
    worker = make_worker()
    client, events, _beat = start_ready(worker)
    probe = PlantProbe(worker.link)
    reader = SharedStateReader.attach(worker.shm)
    try:
        # the target (ESTOP_TARGET_S) is test_estop_latency_meets_its_target's, in the timing step
        latency_s = estop_mid_ramp(client, probe)
        assert latency_s < ESTOP_LOADED_BOUND_S, f"pressure off {latency_s * 1e3:.1f} ms after the e-stop"

        # (a status is answered at the start of a tick, with the last tick's DAQ reading)
        st = wait_status(client, lambda s: s["phase"] == "e-stop" and s["pressure"] == "off", 5.0)
        assert st["fault"] == "e-stop"
        snap = reader.snapshot()
        assert snap["phase"] == PHASE_CODES["e-stop"] and int(snap["pressure_state"][0]) == 0
        assert "emergency" in events.wait("abort", 5.0)["reason"]
        # valves closed without oil: the command drives nothing; a loaded piston only
        # creeps back through its leakage (c_leak·f), unloading the specimen
        forces_then = np.abs(probe.reading()[6:12])
        after = probe.sample(0.3)
        creep = after["strokes"].max(axis=0) - after["strokes"].min(axis=0)
        leak = ActuatorModel().leakage_m_s_per_n
        assert np.all(creep <= leak * forces_then * (after["time"][-1] - after["time"][0]) * 1.2 + 1.5e-5)
        assert np.all(np.abs(probe.reading()[6:12]) <= forces_then + 30.0)

        # latched: nothing starts, no pressure, no balance, until the fault is reset
        for method, params in (("step", {"target": [0.001, 0, 0, 0, 0, 0]}),
                               ("jog", {"actuator": "X1", "delta_m": 1e-4}),
                               ("pressure", {"state": "low"}), ("pressure", {"state": "high"}),
                               ("auto_balance", {})):
            assert refused(client, method, **params).code == "fault", method
        assert probe.pressure_code() == 0
        assert client.call("fault_reset") == {"phase": "idle"}
        # pressure is off: still no motion
        assert "pressure" in start_refused(client, events, "step", target=[0.001, 0, 0, 0, 0, 0],
                                           settings=SHORT)
        assert status(client)["phase"] == "idle"

        # the safe start again, then motion works
        safe_start(client)
        assert probe.pressure_code() == 2
        data = run_step(client, events, [0.001, 0, 0, 0, 0, 0])
        assert np.allclose(data["record"]["measured"][:3], [0.001, 0, 0], atol=POSE_TOL_M)
    finally:
        reader.close()
        probe.close()


def _thread_policies(pid: int) -> list[tuple[int, int]]:
    """(policy, priority) of each of the process's threads."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out.append((os.sched_getscheduler(int(task.name)), os.sched_getparam(int(task.name)).sched_priority))
        except OSError:
            continue                               # the thread ended meanwhile
    return out


def test_estop_path_threads_run_real_time_below_the_loop(make_worker):
    """The e-stop acts on the channel's reading thread: in real time it runs SCHED_FIFO
    just below the loop, so nothing of normal priority (the backend, a flood of
    viewers) can delay it, and it never preempts the loop."""
    worker = make_worker()
    client, _events, _beat = start_ready(worker)
    if "SCHED_FIFO" not in worker.log_text():
        pytest.skip("real-time scheduling refused on this machine (needs CAP_SYS_NICE)")
    client.call("status")                          # the reading and writing threads have looked
    policies = _thread_policies(worker.process.pid)
    loop = [p for p in policies if p == (os.SCHED_FIFO, 50)]
    channel = [p for p in policies if p == (os.SCHED_FIFO, 45)]
    assert len(loop) == 1, policies
    assert len(channel) >= 2, policies             # one reader and one writer per client at least


def test_estop_requires_auto_balance_before_pressure(make_worker):
    worker = make_worker()
    client, _events, _beat = start_ready(worker)
    client.call("estop")
    wait_status(client, lambda s: s["phase"] == "e-stop" and s["pressure"] == "off", 5.0)
    client.call("fault_reset")
    # DESIGN §5.4.1: switching pressure off clears the balance; an e-stop switches it off
    assert status(client)["balanced"] is False
    assert refused(client, "pressure", state="high").code
    assert refused(client, "pressure", state="low").code


# ---- 5. malformed and unsafe commands ------------------------------------------------------------------
def raw_exchange(path: str, lines: list[bytes], timeout_s: float = 10.0) -> list[dict]:
    """Send raw request lines on a fresh connection; the non-event replies, one per line."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    sock.connect(path)
    try:
        sock.sendall(b"".join(lines))
        replies, buffer = [], b""
        while len(replies) < len(lines):
            chunk = sock.recv(65536)
            assert chunk, "the worker closed the connection"
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                message = json.loads(line)
                if "event" not in message:
                    replies.append(message)
        return replies
    finally:
        sock.close()


def test_malformed_and_unsafe_commands_are_refused_and_change_nothing(make_worker):
    worker = make_worker()
    client, events, _beat = start_ready(worker, balance=False)
    probe = PlantProbe(worker.link)
    try:
        # pressure before the auto-balance: the interlock
        error = refused(client, "pressure", state="high")
        assert "balance" in str(error)
        assert probe.pressure_code() == 0 and status(client)["pressure"] == "off"
        safe_start(client)
        before = probe.sample(0.2)["strokes"].mean(axis=0)
        st0 = status(client)

        cases = [
            ("unknown-method", "teleport", {"pose": [0] * 6}),
            ("invalid-params", "step", {"target": [float("nan"), 0, 0, 0, 0, 0]}),
            ("invalid-params", "move", {"pose": [0, 0, float("inf"), 0, 0, 0]}),
            (None, "step", {"target": [0.001, 0, 0, 0, 0]}),                       # five values
            (None, "move", {"pose": [0.001, 0, 0, 0, 0, 0, 0]}),                   # seven
            (None, "step", {"target": "far"}),
            ("invalid-params", "jog", {"actuator": "X9", "delta_m": 1e-4}),
            ("invalid-params", "jog", {"actuator": "X1"}),
            ("invalid-params", "step", {"target": [0.001, 0, 0, 0, 0, 0], "speed": 3}),
            ("invalid-params", "step", {"target": [0.001, 0, 0, 0, 0, 0],
                                        "settings": {"ramp_time_s": -1.0}}),
            (None, "step", {"target": [0.001, 0, 0, 0, 0, 0], "load_axes": ["warp"]}),
            ("invalid-params", "pressure", {"state": "max"}),
            (None, "playlist", {"targets": []}),
            (None, "playlist", {"file": "/nonexistent/playlist.json"}),
            ("invalid-params", "function", {"shape": "sine", "amplitude": [1e-3] * 6,
                                            "frequency_hz": 500.0}),
            ("invalid-params", "ack", {"up_to": "all"}),
            (None, "ack", {"up_to": 5}),                                          # nothing to ack
        ]
        for code, method, params in cases:
            error = refused(client, method, **params)
            assert error.code and str(error).strip(), (method, params)
            if code is not None:
                assert error.code == code, (method, params, error)
        unknown = refused(client, "teleport")
        assert "step" in str(unknown) and "estop" in str(unknown)          # lists what exists

        # requests that are not even requests
        replies = raw_exchange(worker.socket, [b"not json\n", b"[1, 2]\n", b'{"id": 5, "method": 7}\n',
                                               b'{"id": 6, "method": "step", "params": [1]}\n',
                                               b'{"id": 8, "method": "ping"}\n'])
        assert [r.get("error", {}).get("code") for r in replies[:4]] == ["bad-request"] * 4
        assert replies[4] == {"id": 8, "result": "pong"}

        # beyond the limits: 60 mm in x (strokes ±50 mm, increments 10 mm) is refused before motion
        reason = start_refused(client, events, "move", pose=[0.06, 0, 0, 0, 0, 0])
        assert "limit on X1" in reason and "limit on x" in reason
        # and a jog past the stroke end (Z1: ±25.4 mm)
        assert "limit on Z1" in start_refused(client, events, "jog", actuator="Z1", delta_m=0.03)

        # nothing changed: same strokes, idle, no step, nothing journalled, still pressurised
        time.sleep(0.2)
        after = probe.sample(0.2)["strokes"].mean(axis=0)
        assert np.abs(after - before).max() < 1e-5, after - before
        st = status(client)
        assert st["phase"] == "idle" and not st["fault"] and st["pressure"] == "high"
        assert st["steps"] == 0 and st["journal"] == {"last_seq": 0, "acked_seq": 0, "unwritten": 0, "failure": ""}
        assert st["target_pose"] == st0["target_pose"]
        assert np.allclose(st["command"], st0["command"], atol=1e-9)
        assert events.named("step") == []
        assert worker.alive
        # and it still works
        data = run_step(client, events, [0.001, 0, 0, 0, 0, 0])
        assert data["seq"] == 1
    finally:
        probe.close()


def test_move_beyond_limits_is_answered_with_an_error(make_worker):
    worker = make_worker()
    client, _events, _beat = start_ready(worker)
    error = refused(client, "move", pose=[0.06, 0, 0, 0, 0, 0])
    assert "limit" in str(error)


def test_step_after_a_hold_starts_where_the_platform_is(make_worker):
    worker = make_worker()
    client, _events, _beat = start_ready(worker)
    probe = PlantProbe(worker.link)
    try:
        client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings={"ramp_time_s": 3.0, "hold_time_s": 0.3})
        wait_mid_ramp(client, probe, 0, 2.0e-3)
        client.call("cancel")
        time.sleep(0.2)
        held_x = pose_of(probe.strokes())[0]
        client.call("step", target=[0.003, 0, 0, 0, 0, 0], settings={"ramp_time_s": 2.0, "hold_time_s": 0.3})
        xs = [pose_of(s)[0] for s in probe.sample(0.4)["strokes"]]
        # from ~2 mm to 3 mm: x should never fall far below where it was held
        assert min(xs) > held_x - 2e-4, f"x fell from {held_x} to {min(xs)}"
    finally:
        probe.close()


# ---- 6. shared-memory hygiene --------------------------------------------------------------------
def test_no_leaked_segments_after_shutdown_or_sigterm(make_worker):
    worker = make_worker()
    worker.start()
    client = worker.connect()
    assert client.call("ping") == "pong"
    assert worker.segments() == {worker.shm, worker.link}
    plant_pid = next(iter(worker.plant_pids))

    # normal shutdown: the state segment and the socket go, the plant (hydraulics) stays
    assert shutdown(worker, client) == 0
    assert worker.segments() == {worker.link}
    assert not Path(worker.socket).exists()
    assert pid_alive(plant_pid)

    # SIGTERM: the same, and the restarted worker used the running plant
    worker.start()
    client = worker.connect()
    assert status(client)["phase"] == "idle"         # the loop runs (SIGTERM handler installed)
    assert worker.plant_pids == {plant_pid}
    assert worker.segments() == {worker.shm, worker.link}
    assert worker.kill(signal.SIGTERM) == 0
    worker.drop_connections()
    assert worker.segments() == {worker.link}
    assert not Path(worker.socket).exists()

    # SIGTERM to the plant: it unlinks its link
    worker.stop_plant()
    assert worker.segments() == set()


def test_sigterm_during_start_up_leaves_nothing(make_worker):
    # A SIGTERM that lands while Worker() is still being built (socket bound, the
    # 15 MB state segment being created and written) must still end in a clean
    # close. Polling at 0.5 ms for the segment to appear catches that window
    # nearly every time; five tries make a miss vanishingly unlikely.
    worker = make_worker(None, clock="virtual", plant="inprocess")
    outcomes = []
    for _ in range(5):
        worker.spawn()
        wait_until(lambda: (SHM_DIR / worker.shm).exists() or worker.process.poll() is not None, 30.0,
                   interval_s=0.0005, message="the state segment to appear")
        worker.process.send_signal(signal.SIGTERM)
        outcomes.append((worker.wait_exit(), sorted(worker.segments()), Path(worker.socket).exists()))
        worker.cleanup()
    assert all(o == (0, [], False) for o in outcomes), outcomes


# ---- virtual clock ----------------------------------------------------------------------------------
def test_virtual_clock_runs_steps_fast_and_journals_them(make_worker):
    worker = make_worker({"heartbeat_timeout_s": 0.0}, clock="virtual", plant="inprocess")
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    safe_start(client)                          # the watchdog is off: no heartbeats needed
    targets = [[0.002, 0, 0, 0, 0, 0], [0.002, 0.002, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]]
    before = time.monotonic()
    assert client.call("playlist", targets=[{"target": t} for t in targets])["started"] == "playlist"
    steps = [events.wait("step", 60.0) for _ in targets]
    assert events.wait("plan-done", 30.0) == {"plan": "playlist"}
    elapsed_s = time.monotonic() - before
    # each record's wall-clock time is its own step's (from the record before): they add up to
    # less than the playlist took, and each is there
    walls = [s["record"]["wall_s"] for s in steps]
    assert all(w > 0 for w in walls) and sum(walls) < elapsed_s, (walls, elapsed_s)
    st = wait_status(client, lambda s: s["phase"] == "idle", 10.0)

    assert [s["seq"] for s in steps] == [1, 2, 3]
    for data, target in zip(steps, targets):
        assert np.allclose(data["record"]["measured"][:3], target[:3], atol=POSE_TOL_M)
        assert data["record"]["duration_s"] >= 6.0            # default 3 s ramp + 3 s hold
    step_times = [s["record"]["time"] for s in steps]
    assert step_times == sorted(step_times)
    assert st["time"] >= 18.0 and st["steps"] == 3
    assert st["timing"]["late_ticks"] == 0
    assert not (Path("/dev/shm") / worker.link).exists()    # no plant process in this mode

    assert shutdown(worker, client) == 0
    assert worker.segments() == set()
    entries = segment_lines(worker.journal)
    assert [e["seq"] for e in entries] == [1, 2, 3]
    assert [e["record"]["target"] for e in entries] == targets
    with StepJournal(worker.journal) as journal:
        assert journal.last_seq == 3 and journal.acked_seq == 0
        assert [e["record"] for e in journal.unacknowledged()] == [s["record"] for s in steps]


@pytest.mark.timing
def test_virtual_clock_runs_faster_than_real_time(make_worker):
    worker = make_worker({"heartbeat_timeout_s": 0.0}, clock="virtual", plant="inprocess")
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    started = time.monotonic()
    safe_start(client)
    assert client.call("playlist", targets=[{"target": [0.002, 0, 0, 0, 0, 0]}])["started"] == "playlist"
    assert events.wait("plan-done", 60.0) == {"plan": "playlist"}
    elapsed_s = time.monotonic() - started
    virtual_s = wait_status(client, lambda s: s["phase"] == "idle", 10.0)["time"]
    assert virtual_s > 1.5 * elapsed_s, f"virtual {virtual_s} s took {elapsed_s} s of wall time"
    assert shutdown(worker, client) == 0
