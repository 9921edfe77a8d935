"""Workers as boxes of a station: the station clock, the hold word, steps that start on a station tick.

Real worker processes (``python -m control_worker --station NAME --box A|B``, real-time
clock, each with its own plant process) around a station block this test creates, as the
backend does. What each box commanded, tick by tick, is read from its own state segment's
sample ring (the command it published, stamped with its station time); what its plant
holds, from its plant link directly.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
from worker_harness import (
    EventLog,
    PlantFaults,
    PlantProbe,
    WorkerProcess,
    refused,
    safe_start,
    status,
    wait_status,
    wait_until,
    virtual_worker,
)

from control_worker.hardware.plant_link import read_truth
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.plant_process import spawn
from control_worker.simulation.station_plant import spawn_station
from control_worker.station.link import Hold, StationLink, StationLinkError
from control_worker.worker.config import WorkerConfig
from control_worker.worker.errors import CommandError
from control_worker.worker.service import Worker
from control_worker.worker.shared_state import SharedStateReader

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

RATE_HZ = 1000.0
START_TIMEOUT_S = 120.0                 # a loaded 2-core machine starts a worker and its plant slowly
CONFIG = {"heartbeat_timeout_s": 0}
LONG_RAMP = {"ramp_time_s": 4.0, "hold_time_s": 0.3}
SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}
HOLD_BOUND_TICKS = 2                    # another box's raise to this box's last command change
SKEW_BOUND_TICKS = 1


class StationWorker(WorkerProcess):
    """A worker run as box ``box`` of station block ``station``; ``own_plant``: its one-box
    plant is started first, given a loaded machine's time (the worker's own start gives a
    plant 10 s), else the worker attaches to the plant already behind its link."""

    def __init__(self, tmp_path: Path, station: str, box: str, own_plant: bool = True, config: dict = CONFIG):
        directory = tmp_path / box
        directory.mkdir()
        super().__init__(directory, config)
        self.station, self.box, self.own_plant = station, box, own_plant

    def command_line(self) -> list[str]:
        return super().command_line() + ["--station", self.station, "--box", self.box]

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        if self.own_plant and not self.plant_pids:
            self.plant_pids.add(spawn(self.link, str(self.config_path), self.rate_hz, timeout_s=timeout_s))
        super().start(timeout_s)


@pytest.fixture
def station(tmp_path):
    """A station block of boxes A and B (hold-all), and a factory of its started, pressurised
    workers (a box's, or the worker given): ``(worker, client, events)``."""
    link = StationLink.create(f"lbcbtest-st-{uuid.uuid4().hex[:10]}", RATE_HZ, ["A", "B"], True)
    made: list[StationWorker] = []

    def start(box: str, worker: StationWorker | None = None):
        worker = worker or StationWorker(tmp_path, link.name, box)
        made.append(worker)
        worker.start()
        client = worker.connect()
        events = EventLog(client)
        safe_start(client)
        return worker, client, events

    yield link, start
    for worker in made:
        worker.cleanup()
    link.unlink()
    link.close()


def commanded(worker: WorkerProcess, link: StationLink, last: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """The box's published commands of its last ``last`` ticks: (station ticks, commands (n, 6))."""
    reader = SharedStateReader.attach(worker.shm)
    try:
        rows = reader.unpack(reader.last(last).rows)
    finally:
        reader.close()
    ticks = np.array([link.tick_of(t) for t in rows["time"]])
    return ticks, np.asarray(rows["actuator_command"])[:, 0, :]


def change_ticks(ticks: np.ndarray, commands: np.ndarray, threshold_m: float = 1e-12) -> np.ndarray:
    """The station ticks whose command differs from the tick before's."""
    moved = np.max(np.abs(np.diff(commands, axis=0)), axis=1) > threshold_m
    return ticks[1:][moved]


def ramping(client) -> None:
    wait_status(client, lambda s: s["phase"] == "ramp", 20.0, "the ramp to run")


def assert_held_within_bound(worker, link: StationLink, raised_tick: int) -> int:
    """The box was moving up to the raise and held in its first or second tick from the raise's
    (``HOLD_BOUND_TICKS``: its tick of the raise's number may have run just before the raise);
    its plant holds that command. Returns the station tick the box held in.

    Counted in the ticks the box ran: a loop stalled past a period (two workers share a core
    here, among other tests' real-time loops) skips tick numbers, and the bound then
    stretches by the stall, as for any tick of the box."""
    wait_until(lambda: commanded(worker, link, 10)[0][-1] > raised_tick + 300, 20.0,
               message="300 ticks after the raise published")
    ticks, commands = commanded(worker, link)
    changes = change_ticks(ticks, commands)
    assert np.any((changes >= raised_tick - 20) & (changes < raised_tick)), "the box was not ramping"
    ran = ticks[ticks >= raised_tick]
    held_tick = int(changes.max())
    assert held_tick in ran[:HOLD_BOUND_TICKS], \
        f"commands changed until tick {held_tick}; the box's ticks from the raise's: {ran[:5].tolist()}"
    probe = PlantProbe(worker.link)
    try:
        held = probe.sample(0.3)["commands"]
    finally:
        probe.close()
    assert np.ptp(held, axis=0).max() == 0.0, "the plant's command still changes"
    np.testing.assert_array_equal(held[-1], commands[-1])
    return held_tick


def test_an_estop_on_one_box_holds_the_other_within_two_ticks_until_reset(station):
    link, start = station
    a, a_client, _ = start("A")
    b, b_client, _ = start("B")
    b_client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings=LONG_RAMP)
    ramping(b_client)
    a_client.call("estop")
    hold = link.hold()
    assert (hold.counter, hold.box, hold.kind) == (1, "A", "e-stop")
    held = wait_status(b_client, lambda s: s["phase"] == "fault", 10.0, "box B to hold")
    assert held["fault_reason"] == "station hold: box A e-stop"
    assert held["station"]["box"] == "B" and held["station"]["hold"]["counter"] == 1
    assert_held_within_bound(b, link, hold.tick)
    assert link.hold().counter == 1, "box B raised the hold word it was held by"
    assert refused(b_client, "step", target=[0.001, 0, 0, 0, 0, 0], settings=SHORT).code == "fault"

    # The station hold survives box B's worker killed and restarted.
    b.kill(signal.SIGKILL)
    b.drop_connections()
    b.start()
    b_client = b.connect()
    restarted = status(b_client)
    assert restarted["phase"] == "fault" and "station hold: box A e-stop" in restarted["fault_reason"]
    assert refused(b_client, "step", target=[0.001, 0, 0, 0, 0, 0], settings=SHORT).code == "fault"

    # The station's reset: fault_reset on every box; then box B moves again.
    assert a_client.call("fault_reset")["phase"] == "idle"
    assert b_client.call("fault_reset")["phase"] == "idle"
    assert link.hold().counter == 1
    assert status(b_client)["pressure"] == "low"         # restarted unclean: lowered to restart_pressure
    b_client.call("pressure", state="high")
    b_client.call("step", target=[0.001, 0, 0, 0, 0, 0], settings=SHORT)
    wait_status(b_client, lambda s: s["phase"] == "idle" and s["steps"] >= 1, 20.0, "box B's step")
    assert status(b_client)["fault"] == ""


def test_a_sensor_fault_in_one_box_holds_the_other(station):
    link, start = station
    a, a_client, _ = start("A")
    b, b_client, _ = start("B")
    b_client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings=LONG_RAMP)
    ramping(b_client)
    faults = PlantFaults(a.link)
    try:
        faults.sensor("nan", 2)
        wait_status(a_client, lambda s: s["phase"] in ("stopped", "fault"), 10.0, "box A to trip")
        hold = link.hold()
        assert (hold.counter, hold.box, hold.kind) == (1, "A", "trip")
        held = wait_status(b_client, lambda s: s["phase"] == "fault", 10.0, "box B to hold")
        assert held["fault_reason"] == "station hold: box A trip"
        assert_held_within_bound(b, link, hold.tick)
    finally:
        faults.clear()
        faults.close()
    assert link.hold().counter == 1


def test_a_fault_in_one_box_holds_the_other(station):
    """Box A's plant dies under it: a fault there (no readings), box B holds."""
    link, start = station
    a, a_client, _ = start("A")
    b, b_client, _ = start("B")
    b_client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings=LONG_RAMP)
    ramping(b_client)
    probe = PlantProbe(a.link)
    plant = probe.pid
    probe.close()
    os.kill(plant, signal.SIGKILL)
    faulted = wait_status(a_client, lambda s: s["phase"] == "fault", 10.0, "box A to fault")
    assert "died" in faulted["fault_reason"]
    hold = link.hold()
    assert (hold.counter, hold.box, hold.kind) == (1, "A", "fault")
    held = wait_status(b_client, lambda s: s["phase"] == "fault", 10.0, "box B to hold")
    assert held["fault_reason"] == "station hold: box A fault"
    assert_held_within_bound(b, link, hold.tick)
    assert link.hold().counter == 1


def test_independent_boxes_hold_alone(station):
    link, start = station
    link.hold_all = False
    a, a_client, _ = start("A")
    b, b_client, b_events = start("B")
    b_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings={"ramp_time_s": 1.5, "hold_time_s": 0.3})
    ramping(b_client)
    a_client.call("estop")
    assert link.hold().counter == 1
    record = b_events.wait("step", 30.0)["record"]
    assert record["converged"] and "ended_early" not in record
    after = status(b_client)
    assert after["fault"] == "" and after["station"]["hold_all"] is False


def test_steps_with_one_start_tick_begin_on_the_same_station_tick(station):
    link, start = station
    a, a_client, a_events = start("A")
    b, b_client, b_events = start("B")
    start_tick = link.tick_now() + int(1.5 * RATE_HZ)
    started = [a_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick),
               b_client.call("move", pose=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick)]
    assert [s["start_tick"] for s in started] == [start_tick] * 2
    waiting = status(a_client)
    assert waiting["phase"] == "hold" and waiting["plan"]["start_tick"] == start_tick
    records = [a_events.wait("step", 30.0)["record"], b_events.wait("step", 30.0)["record"]]
    for record in records:
        assert record["converged"] and record["start_tick"] == start_tick
        # On its tick, unless that tick ran more than a period late (an overrun skips its index).
        assert start_tick <= record["ramp_started_tick"] <= start_tick + SKEW_BOUND_TICKS
    assert abs(records[0]["ramp_started_tick"] - records[1]["ramp_started_tick"]) <= SKEW_BOUND_TICKS
    # What the boxes commanded: the first change of each comes on the start tick or the next.
    firsts = []
    for worker in (a, b):
        ticks, commands = commanded(worker, link)
        changes = change_ticks(ticks, commands, threshold_m=1e-13)
        first = int(changes[changes >= start_tick - 50].min())
        assert start_tick <= first <= start_tick + 1 + SKEW_BOUND_TICKS, (worker.box, first, start_tick)
        firsts.append(first)
    assert abs(firsts[0] - firsts[1]) <= SKEW_BOUND_TICKS


def test_late_and_far_start_ticks_are_refused_and_change_nothing(station):
    link, start = station
    a, a_client, _ = start("A")
    now = link.tick_now()
    late = refused(a_client, "step", target=[0.001, 0, 0, 0, 0, 0], settings=SHORT, start_tick=now - 5)
    assert late.code == "late" and "is past" in str(late)
    far = refused(a_client, "move", pose=[0.001, 0, 0, 0, 0, 0], settings=SHORT,
                  start_tick=link.tick_now() + int(10 * RATE_HZ) + 500)
    assert far.code == "too-far-ahead"
    beyond = refused(a_client, "step", target=[0.2, 0, 0, 0, 0, 0], settings=SHORT,
                     start_tick=link.tick_now() + 2000)
    assert beyond.code == "limit"
    for bad in (1.5, True, -1):
        assert refused(a_client, "step", target=[0.001, 0, 0, 0, 0, 0], start_tick=bad).code == "invalid-params"
    after = status(a_client)
    assert after["phase"] == "idle" and after["plan"] is None and after["steps"] == 0


def test_a_cancel_before_the_start_tick_ends_the_step_as_ended_early(station):
    link, start = station
    a, a_client, a_events = start("A")
    start_tick = link.tick_now() + int(3 * RATE_HZ)
    a_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick)
    before = status(a_client)["command"]
    a_client.call("cancel")
    record = a_events.wait("step", 10.0)["record"]
    assert record["ended_early"] == "cancelled by the operator" and not record["converged"]
    assert (record["start_tick"], record["ramp_started_tick"]) == (start_tick, None)
    wait_until(lambda: link.tick_now() > start_tick + 200, 10.0, message="past the start tick")
    after = status(a_client)
    assert after["phase"] == "idle" and after["steps"] == 0
    np.testing.assert_allclose(after["command"], before, atol=2e-5)     # held where it was: it never ramped

    # A station hold before the start tick (box B's raise, written here as its worker would).
    start_tick = link.tick_now() + int(3 * RATE_HZ)
    a_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick)
    link.raise_hold("B", "e-stop", link.tick_now())
    record = a_events.wait("step", 10.0)["record"]
    assert record["ended_early"] == "station hold: box B e-stop"
    assert (record["start_tick"], record["ramp_started_tick"]) == (start_tick, None)
    assert status(a_client)["phase"] == "fault"


@pytest.mark.timing
def test_on_the_station_plant_the_plants_truth_shows_one_start_tick_and_the_hold(station, tmp_path):
    """Both boxes behind one station plant (``control_worker.simulation.station_plant``, on the
    station's ticks): its own record of each box's commands (``plant_link.read_truth``) shows
    the two ramps starting within a tick of each other, box B's commands still within two
    ticks of box A's e-stop, and box A's pressure off within two ticks of it. (A timing test:
    the plant sees what the workers wrote when they wrote it, so a loop stalled on a loaded
    machine shows.)"""
    link, start = station
    workers = {box: StationWorker(tmp_path, link.name, box, own_plant=False) for box in ("A", "B")}
    document = tmp_path / "station.json"
    document.write_text(json.dumps({"boxes": [{"id": "A"}, {"id": "B"}]}))
    plant = spawn_station(str(document), {box: w.link for box, w in workers.items()}, link.epoch_ns, RATE_HZ,
                          timeout_s=START_TIMEOUT_S)
    (a, a_client, a_events), (b, b_client, b_events) = (start(box, workers[box]) for box in ("A", "B"))
    assert {a.plant_pids.pop(), b.plant_pids.pop()} == {plant}, "the workers started plants of their own"
    a.plant_pids.add(plant)

    start_tick = link.tick_now() + int(1.5 * RATE_HZ)
    a_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick)
    b_client.call("step", target=[0.002, 0, 0, 0, 0, 0], settings=SHORT, start_tick=start_tick)
    # Read early: a later quiet spell and change (the convergence phase) is a motion start too.
    wait_until(lambda: min(read_truth(w.link)["tick"] for w in (a, b)) > start_tick + 50, 20.0,
               message="50 plant ticks into the ramps")
    started = [read_truth(w.link)["motion_started_at"] for w in (a, b)]
    a_events.wait("step", 30.0)
    b_events.wait("step", 30.0)
    assert all(start_tick <= t <= start_tick + 2 + SKEW_BOUND_TICKS for t in started), (started, start_tick)
    assert abs(started[0] - started[1]) <= SKEW_BOUND_TICKS

    b_client.call("step", target=[0.004, 0, 0, 0, 0, 0], settings=LONG_RAMP)
    ramping(b_client)
    a_client.call("estop")
    hold = link.hold()
    wait_status(b_client, lambda s: s["phase"] == "fault", 10.0, "box B to hold")
    wait_until(lambda: read_truth(b.link)["tick"] > hold.tick + 300, 20.0, message="300 plant ticks")
    assert_held_within_bound(b, link, hold.tick)
    truth_a, truth_b = read_truth(a.link), read_truth(b.link)
    assert 0 <= truth_a["pressure_off_at"] - hold.tick <= HOLD_BOUND_TICKS
    # Held before its fault is latched: the state file's write (ms on a loaded disk) came
    # first once, and the plant saw the hold 3-5 ticks after the raise.
    assert truth_b["commands_changed_at"] - hold.tick <= HOLD_BOUND_TICKS, (truth_b, hold)
    assert truth_b["pressure_off_at"] is None


def test_a_mixed_step_starts_on_its_tick_and_its_load_target_is_checked_when_it_comes(station, tmp_path):
    link, start = station
    stiffness = SimulatedBox(WorkerConfig().hardware).specimen.elastic_stiffness().tolist()
    config = {**CONFIG, "mixed_mode": {"initial_stiffness": stiffness}}
    a, a_client, a_events = start("A", StationWorker(tmp_path, link.name, "A", config=config))
    beyond = refused(a_client, "step", target=[0.001, 0, 1e9, 0, 0, 0], load_axes=["z"],
                     start_tick=link.tick_now() + 2000)
    assert beyond.code == "limit" and status(a_client)["plan"] is None
    start_tick = link.tick_now() + int(1.5 * RATE_HZ)
    started = a_client.call("step", target=[0.001, 0, 0, 0, 0, 0], load_axes=["z"], start_tick=start_tick)
    assert started["started"] == "mixed" and status(a_client)["phase"] == "hold"
    record = a_events.wait("step", 60.0)["record"]
    assert record["kind"] == "mixed-step" and record["start_tick"] == start_tick
    assert start_tick <= record["ramp_started_tick"] <= start_tick + SKEW_BOUND_TICKS


# ---- the station block ------------------------------------------------------------------------------
def dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                           text=True, check=True)
    return int(child.stdout)


@pytest.fixture
def block_name():
    name = f"lbcbtest-st-{uuid.uuid4().hex[:10]}"
    yield name
    with contextlib.suppress(FileNotFoundError):
        (Path("/dev/shm") / name).unlink()


def test_a_block_in_use_is_kept_with_its_epoch_and_a_dead_one_is_reclaimed(block_name):
    first = StationLink.create(block_name, RATE_HZ, ["A", "B"], True)
    assert first.epoch_ns <= time.perf_counter_ns() and first.box_ids == ("A", "B")
    first.raise_hold("B", "trip", 7)
    again = StationLink.create(block_name, RATE_HZ, ["A", "B"], False)     # its creator (this process) lives
    assert again.epoch_ns == first.epoch_ns and first.hold_all is False
    assert again.hold() == Hold(1, "B", "trip", 7)
    with pytest.raises(ValueError, match="in use at 1000 Hz"):
        StationLink.create(block_name, 500.0, ["A", "B"], True)
    with pytest.raises(ValueError, match="in use"):
        StationLink.create(block_name, RATE_HZ, ["A"], True)
    # Its creator gone, a live member keeps it (workers adopted across a backend restart).
    first.values[2] = dead_pid()
    first.join("A")
    kept = StationLink.create(block_name, RATE_HZ, ["A", "B"], True)
    assert kept.epoch_ns == first.epoch_ns and kept.hold().counter == 1
    # Creator and members gone: reclaimed, a new epoch, no raises.
    first.values[2] = dead_pid()
    first.leave("A")
    epoch = first.epoch_ns
    for link in (first, again, kept):
        link.close()
    fresh = StationLink.create(block_name, RATE_HZ, ["A", "B"], True)
    try:
        assert fresh.epoch_ns > epoch and fresh.hold() == Hold(0, None, None, None)
    finally:
        fresh.close()


def test_the_block_outlives_the_process_that_created_it(block_name):
    """No resource tracker unlinks it behind the workers when the backend exits."""
    code = ("import sys; from control_worker.station.link import StationLink; "
            "StationLink.create(sys.argv[1], 1000.0, ['A', 'B'], True)")
    subprocess.run([sys.executable, "-c", code, block_name], cwd=Path(__file__).resolve().parents[2], check=True,
                   capture_output=True, timeout=60)
    assert (Path("/dev/shm") / block_name).exists()
    link = StationLink.attach(block_name)
    try:
        assert link.box_ids == ("A", "B") and not link.in_use
    finally:
        link.close()


def test_bad_requests_of_the_block_are_refused(block_name):
    with pytest.raises(StationLinkError, match="no station block"):
        StationLink.attach(block_name)
    for boxes in ([], ["A", "A"], ["D"], ["A", "B", "C", "A"]):
        with pytest.raises(ValueError, match="one to three distinct boxes"):
            StationLink.create(block_name, RATE_HZ, boxes, True)
    link = StationLink.create(block_name, RATE_HZ, ["A", "B"], True)
    try:
        with pytest.raises(ValueError, match="unknown kind"):
            link.raise_hold("A", "smoke", 1)
        with pytest.raises(ValueError, match="hold_all is true or false"):
            link.hold_all = 1
        with pytest.raises(ValueError, match="not in station"):
            link.member("C")
        link.join("A", pid=os.getppid())
        with pytest.raises(ValueError, match="already has a live worker"):
            link.member("A")
        assert link.hold() == Hold(0, None, None, None) and link.hold_all is True
    finally:
        link.close()


# ---- in process: a worker's refusals that need no real time ----------------------------------------
def test_start_tick_is_refused_outside_a_station_and_on_the_virtual_clock(tmp_path):
    worker = virtual_worker(tmp_path)
    try:
        with pytest.raises(CommandError, match="not in a station") as refusal:
            worker._step({"target": [0.001, 0, 0, 0, 0, 0], "start_tick": 10})
        assert refusal.value.code == "not-in-station" and worker.plan is None
    finally:
        worker.close()
    link = StationLink.create(f"lbcbtest-st-{uuid.uuid4().hex[:10]}", RATE_HZ, ["A"], True)
    try:
        worker = Worker(WorkerConfig(heartbeat_timeout_s=0), str(tmp_path / "v.sock"),
                        f"lbcbtest-{uuid.uuid4().hex[:8]}", tmp_path / "station-journal", clock="virtual",
                        station=(link.name, "A"))
        try:
            with pytest.raises(CommandError, match="virtual clock") as refusal:
                worker._move({"pose": [0.001, 0, 0, 0, 0, 0], "start_tick": link.tick_now() + 100})
            assert refusal.value.code == "virtual-clock" and worker.plan is None
        finally:
            worker.close()
        assert link.member_pid("A") == 0, "a closed worker left its member pid"
    finally:
        link.unlink()
        link.close()


def test_a_late_tick_keeps_the_clock_on_the_station_grid(monkeypatch):
    """A loop woken more than a period late skips the missed ticks and goes on at origin + k·period,
    not a period after wherever it woke: the boxes of a station stay on the same ticks."""
    from control_worker.worker import clock as clock_module

    now = [1_000_000_000]

    def perf_counter_ns() -> int:           # a clock that moves 10 µs a look (the spin ends)
        now[0] += 10_000
        return now[0]

    monkeypatch.setattr(clock_module.time, "perf_counter_ns", perf_counter_ns)
    monkeypatch.setattr(clock_module.time, "sleep", lambda s: now.__setitem__(0, now[0] + int(s * 1e9)))
    clock = clock_module.RealtimeClock(1000.0, origin_ns=0)
    clock.wait()
    now[0] += 3_400_000                         # descheduled for 3.4 ms
    _tick, _period, lateness, overrun = clock.wait()
    assert overrun
    clock.wait()
    assert clock._next_ns % 1_000_000 == 0, clock._next_ns       # back on the millisecond grid
