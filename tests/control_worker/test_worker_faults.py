"""The worker's loop cannot be knocked over: faults in a tick, journal failures, bad lines.

The worker runs in this process on the virtual clock with the simulated box in
process (``worker.daq.box``), so a fault is injected exactly where it is wanted
and every tick is driven by the test. The same faults against the real worker
and plant processes are in ``test_worker_fault_injection.py``.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import pytest

from control_worker.worker import journal as journal_module
from control_worker.worker.channel import Request
from control_worker.worker.client import WorkerClient
from control_worker.worker.service import Worker
from worker_harness import run_ticks, virtual_worker

SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}


@pytest.fixture
def worker(tmp_path):
    w = virtual_worker(tmp_path)
    w.events = []
    broadcast = w.channel.broadcast

    def recording(event, data):
        w.events.append((event, data))
        broadcast(event, data)

    w.channel.broadcast = recording
    yield w
    w.close()


def run_until_idle(worker: Worker, max_ticks: int = 20_000) -> None:
    for _ in range(max_ticks):
        if worker.plan is None and worker.runner.activity is None:
            return
        run_ticks(worker, 1)
    raise AssertionError(f"still {worker.phase} after {max_ticks} ticks")


def handle(worker: Worker, method: str, params: dict):
    """Handle one request as the loop would: its result, or its error code."""
    sent = []

    class Recorder:
        def send(self, message):
            sent.append(message)

    worker._handle(Request(Recorder(), 1, method, params))
    reply = sent[-1]
    return reply["error"]["code"] if "error" in reply else reply["result"]


def aborts(worker: Worker) -> list[dict]:
    return [data for event, data in worker.events if event == "abort"]


def wait_journaled(worker: Worker, seq: int) -> None:
    """Let the journal thread catch up (it runs beside the virtual clock)."""
    for _ in range(500):
        if worker.journal.last_seq >= seq and worker._journaler.unwritten == 0:
            return
        worker._journaler.join(0.01)
    raise AssertionError(f"journal at seq {worker.journal.last_seq}, expected {seq}")


# ---- any exception inside a tick is a fault, never the end of the loop ------------------------------
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_a_bad_stroke_reading_mid_step_holds_and_the_loop_carries_on(worker, monkeypatch, bad):
    """A NaN stroke reading mid-step ended the loop (tick_pose raised ValueError)."""
    box = worker.daq.box
    worker._step({"target": [0.002, 0, 0, 0, 0, 0], "settings": SHORT})
    run_ticks(worker, 100)                                   # mid-ramp
    assert worker.phase == "ramp"
    read = box.read_strokes
    monkeypatch.setattr(box, "read_strokes", lambda: [bad, *read()[1:]])
    worker.run(seconds=worker.clock.wait()[0] + 0.3)     # returns: the loop did not die
    assert worker.plan is None and worker.runner.activity is None
    assert len(aborts(worker)) == 1, worker.events       # once, not every tick
    assert "X1" in aborts(worker)[0]["reason"]
    held = list(box.actuators.commands)
    run_ticks(worker, 200)
    assert box.actuators.commands == held                # the command holds
    assert len(aborts(worker)) == 1
    assert handle(worker, "step", {"target": [0.001, 0, 0, 0, 0, 0]}) in ("fault", "stopped")

    monkeypatch.undo()                                   # the sensor is repaired
    run_ticks(worker, 2)
    assert handle(worker, "fault_reset", {})["phase"] == "idle"
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    assert worker.phase == "idle" and worker.runner.step_count == 1
    wait_journaled(worker, 1)


def test_any_exception_in_a_tick_is_a_fault_not_the_end_of_the_loop(worker, monkeypatch):
    box = worker.daq.box
    worker._step({"target": [0.002, 0, 0, 0, 0, 0], "settings": SHORT})
    run_ticks(worker, 100)

    def broken_adc():
        raise ZeroDivisionError("ADC driver bug")

    monkeypatch.setattr(box, "read_forces", broken_adc)
    worker.run(seconds=worker.clock.wait()[0] + 0.3)     # returns: the loop did not die
    assert worker.phase == "fault"
    assert worker.plan is None and worker.runner.activity is None
    status = worker._status({})
    assert status["fault"] == "fault" and "ZeroDivisionError" in status["fault_reason"]
    assert len(aborts(worker)) == 1, worker.events       # once, not every tick
    held = list(box.actuators.commands)
    run_ticks(worker, 200)
    assert box.actuators.commands == held                # the command holds
    assert box.pressure.value == "high"                  # a hold keeps the pressure
    assert handle(worker, "step", {"target": [0.001, 0, 0, 0, 0, 0]}) == "fault"

    monkeypatch.undo()
    assert handle(worker, "fault_reset", {})["phase"] == "idle"
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    assert worker.phase == "idle" and worker.runner.step_count == 1


def test_an_exception_in_a_plan_is_a_fault(worker):
    def broken_plan():
        yield ("record", None)                           # None has no to_dict: AttributeError

    worker.plan, worker.plan_name = broken_plan(), "broken"
    run_ticks(worker, 2)
    assert worker.phase == "fault" and worker.plan is None
    assert "AttributeError" in worker.fault_reason
    assert len(aborts(worker)) == 1


def test_an_exception_in_a_command_handler_is_answered_and_a_fault(worker, monkeypatch):
    monkeypatch.setitem(worker._handlers, "cancel", lambda params: {}["missing"])
    error = handle(worker, "cancel", {})
    assert "internal" in error
    assert worker.phase == "fault"
    run_ticks(worker, 10)                                    # the loop carries on
    assert worker.runner.tick_count >= 10


def test_an_answer_that_is_not_json_is_answered_and_a_fault(worker, monkeypatch):
    """A handler that returns what JSON cannot carry (a numpy bool) is a bug: the request gets
    an internal error, the box holds, the loop carries on (it used to end the worker)."""
    import numpy as np

    monkeypatch.setitem(worker._handlers, "cancel", lambda params: {"phase": np.bool_(True)})
    sent = []

    class Socketlike:                       # serialises as the channel's client does
        def send(self, message):
            sent.append(json.loads(json.dumps(message)))

    worker._handle(Request(Socketlike(), 1, "cancel", {}))
    assert sent[-1]["error"]["code"] == "internal", sent
    assert worker.phase == "fault"
    run_ticks(worker, 10)
    assert worker.runner.tick_count >= 10


def test_a_failure_to_publish_is_a_fault(worker, monkeypatch):
    def broken(*args):
        raise BufferError("segment gone")

    monkeypatch.setattr(worker.shm, "stage", broken)
    run_ticks(worker, 5)
    assert worker.phase == "fault" and "BufferError" in worker.fault_reason
    assert len(aborts(worker)) == 1


# ---- the journal off the tick, and its failures seen -------------------------------------------------
def test_a_journal_that_cannot_write_is_a_fault_and_loses_no_step(worker, monkeypatch):
    real_fsync = journal_module.os.fsync

    def disk_full(fd):
        raise OSError(28, "No space left on device")

    backend = WorkerClient(worker.channel.path)
    monkeypatch.setattr(journal_module.os, "fsync", disk_full)
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    for _ in range(500):                                 # the journal thread meets the full disk
        if worker._journaler.failure:
            break
        worker._journaler.join(0.01)
    run_ticks(worker, 2)
    assert worker._journaler.is_alive()                  # no thread death
    status = worker._status({})
    assert status["phase"] == "fault" and "No space left" in status["fault_reason"]
    assert status["journal"]["unwritten"] == 1 and "No space left" in status["journal"]["failure"]
    assert [m for m in list(backend.events.queue) if m["event"] == "step"] == []   # not on disk: not sent
    assert len(aborts(worker)) == 1
    assert "fault" in handle(worker, "step", {"target": [0.0, 0, 0, 0, 0, 0]})

    # still full at the reset: the fault comes back, with the reason
    worker._fault_reset({})
    for _ in range(500):
        run_ticks(worker, 1)
        if worker.phase == "fault":
            break
        worker._journaler.join(0.01)                     # let the journal thread retry
    assert worker.phase == "fault" and worker._journaler.unwritten == 1

    monkeypatch.setattr(journal_module.os, "fsync", real_fsync)     # space freed
    worker._fault_reset({})
    wait_journaled(worker, 1)
    run_ticks(worker, 2)
    assert worker.phase == "idle"
    step = backend.wait_for("step", 5.0)
    assert step["seq"] == 1 and step["record"]["step"] == 1 and not step.get("redelivered")
    backend.close()
    worker._step({"target": [0.0, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    wait_journaled(worker, 2)
    assert [e["record"]["step"] for e in worker.journal.unacknowledged()] == [1, 2]


def test_a_journal_failure_that_cannot_be_undone_is_cleared_by_reopening_without_a_duplicate(
        worker, monkeypatch):
    backend = WorkerClient(worker.channel.path)
    for _ in range(500):                             # its redelivery (nothing) done: it gets live steps
        if worker._journaler._listeners:
            break
        worker._journaler.join(0.01)

    def io_error(*args):
        raise OSError(5, "Input/output error")

    monkeypatch.setattr(journal_module.os, "fsync", io_error)
    monkeypatch.setattr(journal_module.os, "ftruncate", io_error)     # the write cannot be undone
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    for _ in range(500):
        if worker._journaler.failure:
            break
        worker._journaler.join(0.01)
    run_ticks(worker, 2)
    assert worker.phase == "fault" and "reopen" in worker.fault_reason
    assert not worker.journal.usable

    monkeypatch.undo()
    worker._fault_reset({})
    step = backend.wait_for("step", 5.0)             # the line had reached the disk: seq 1, once
    assert step["seq"] == 1 and step["record"]["step"] == 1
    wait_journaled(worker, 1)
    assert worker.journal.usable and worker._journaler.unwritten == 0
    worker._step({"target": [0.0, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    wait_journaled(worker, 2)
    assert [e["record"]["step"] for e in worker.journal.unacknowledged()] == [1, 2]
    assert backend.wait_for("step", 5.0)["seq"] == 2
    backend.close()


def test_acks_are_recorded_off_the_loop_thread(worker, monkeypatch):
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    wait_journaled(worker, 1)
    loop_thread = threading.current_thread()
    seen = []
    acknowledge = worker.journal.acknowledge
    monkeypatch.setattr(worker.journal, "acknowledge",
                        lambda seq: (seen.append(threading.current_thread()), acknowledge(seq)))
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.connect(worker.channel.path)
    reader = client.makefile("rb")
    try:
        client.sendall(b'{"id": 3, "method": "ack", "params": {"up_to": 1}}\n'
                       b'{"id": 4, "method": "ack", "params": {"up_to": 9}}\n')
        replies = {}
        while len(replies) < 2:
            run_ticks(worker, 1)
            client.settimeout(0.05)
            try:
                message = json.loads(reader.readline())
            except (TimeoutError, OSError, ValueError):
                continue
            if "id" in message:
                replies[message["id"]] = message
    finally:
        reader.close()
        client.close()
    assert replies[3]["result"] == {"acked_seq": 1}
    assert replies[4]["error"]["code"] == "invalid-params"
    assert seen and all(thread is not loop_thread for thread in seen)
    assert worker.journal.acked_seq == 1


def test_a_new_client_gets_the_redelivered_steps_before_the_live_ones(worker, monkeypatch):
    worker._step({"target": [0.001, 0, 0, 0, 0, 0], "settings": SHORT})
    run_until_idle(worker)
    wait_journaled(worker, 1)
    unacknowledged = worker.journal.unacknowledged
    reading = threading.Event()

    def slow_unacknowledged():
        reading.set()
        time.sleep(0.3)                                  # a slow disk while the next step completes
        return unacknowledged()

    monkeypatch.setattr(worker.journal, "unacknowledged", slow_unacknowledged)
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.connect(worker.channel.path)
    reader = client.makefile("rb")
    try:
        assert reading.wait(5.0)
        worker._journaler.put({"step": 2, "kind": "step"})
        client.settimeout(5.0)
        seqs = []
        while 2 not in seqs or len(seqs) < 2:
            message = json.loads(reader.readline())
            if message.get("event") == "step":
                seqs.append(message["data"]["seq"])
    finally:
        reader.close()
        client.close()
    assert seqs[:2] == [1, 2]


# ---- a bad line is discarded, the connection stays ------------------------------------------------------
def _exchange(path: str, payloads: list[bytes], worker: Worker, replies_expected: int) -> list[dict]:
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.connect(path)
    client.settimeout(10.0)
    buffer, replies = b"", []
    try:
        for payload in payloads:
            client.sendall(payload)
        client.settimeout(0.05)
        for _ in range(2000):
            run_ticks(worker, 1)
            try:
                chunk = client.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                break
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                message = json.loads(line)
                if "id" in message:
                    replies.append(message)
            if len(replies) >= replies_expected:
                break
    finally:
        client.close()
    return replies


def test_an_oversized_line_is_discarded_and_the_connection_kept(worker):
    huge = b'{"id": 11, "method": "status", "params": {"pad": "' + b"x" * (3 << 20) + b'"}}\n'
    replies = _exchange(worker.channel.path, [huge, b'{"id": 12, "method": "ping"}\n',
                                              b"not json\n", b'{"id": 13, "method": 7}\n',
                                              b'{"id": 14, "method": "status"}\n'], worker, 5)
    by_id = {r["id"]: r for r in replies}
    assert by_id[11]["error"]["code"] == "too-large"
    assert by_id[12] == {"id": 12, "result": "pong"}
    assert by_id[None]["error"]["code"] == "bad-request"
    assert by_id[13]["error"]["code"] == "bad-request"
    assert by_id[14]["result"]["phase"] == "idle"


def test_an_oversized_line_without_an_id_is_answered_with_a_null_id(worker):
    huge = b'{"method": "status", "params": {"pad": [' + b"1," * (1 << 20) + b'1]}}\n'
    replies = _exchange(worker.channel.path, [huge, b'{"id": 2, "method": "ping"}\n'], worker, 2)
    assert [r["id"] for r in replies] == [None, 2]
    assert replies[0]["error"]["code"] == "too-large"
