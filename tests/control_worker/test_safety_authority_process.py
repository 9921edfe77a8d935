"""The safety authority on the real worker and its plant process (realtime clock).

The truth is read from the plant link (:class:`PlantProbe`), never from the
worker's report of itself: an e-stop followed at once by a pressure request
must leave the plant at pressure off; a latched trip must survive a ``kill -9``
of the worker and its restart; a restarted worker holds and says why.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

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
)

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

ROBUST = {"heartbeat_timeout_s": 3.0}
SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}


@pytest.fixture
def worker(tmp_path):
    made = WorkerProcess(tmp_path, ROBUST)
    yield made
    made.cleanup()


def _ready(worker: WorkerProcess):
    worker.start()
    client = worker.connect()
    events = EventLog(client)
    beat = worker.heartbeat()
    beat.wait_beats(1)
    safe_start(client)
    return client, events, beat


def _send_lines(path: str, lines: list[dict]) -> socket.socket:
    """Write ``lines`` in one write on a fresh connection (no gap between them)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.connect(path)
    sock.sendall(b"".join(json.dumps(line).encode() + b"\n" for line in lines))
    return sock


@pytest.mark.parametrize("then", ["high", "low"])
def test_an_estop_is_never_undone_by_a_pressure_request_right_behind_it(worker, then):
    client, _events, _beat = _ready(worker)
    probe = PlantProbe(worker.link)
    try:
        for attempt in range(3):
            assert probe.pressure_code() == 2
            sock = _send_lines(worker.socket, [{"id": 1, "method": "estop", "params": {}},
                                               {"id": 2, "method": "pressure", "params": {"state": then}}])
            start = probe.reading()[19]
            wait_until(lambda: probe.reading()[19] > start + 0.3, 20.0, message="0.3 s of plant time")
            sock.close()
            assert probe.pressure_code() == 0, f"attempt {attempt}: the plant is pressurised after an e-stop"
            st = status(client)
            assert st["phase"] == "e-stop" and st["pressure"] == "off"
            # a pressure request after the e-stop, before a reset: refused, the plant stays off
            assert refused(client, "pressure", state="low").code in ("fault", "e-stop")
            assert probe.pressure_code() == 0
            client.call("fault_reset")
            safe_start(client)
    finally:
        probe.close()


def test_two_connections_estop_and_pressure_with_no_gap(worker):
    client, _events, _beat = _ready(worker)
    probe = PlantProbe(worker.link)
    try:
        a = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        b = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        a.connect(worker.socket)
        b.connect(worker.socket)
        time.sleep(0.1)
        a.sendall(b'{"id": 1, "method": "estop", "params": {}}\n')
        b.sendall(b'{"id": 1, "method": "pressure", "params": {"state": "high"}}\n')
        start = probe.reading()[19]
        wait_until(lambda: probe.reading()[19] > start + 0.3, 20.0, message="0.3 s of plant time")
        assert probe.pressure_code() == 0
        a.close()
        b.close()
    finally:
        probe.close()


def test_a_latched_trip_survives_a_kill9_and_the_restarted_worker_holds(worker):
    client, events, _beat = _ready(worker)
    faults = PlantFaults(worker.link)
    probe = PlantProbe(worker.link)
    try:
        faults.sensor("nan", 3)                             # Z1's LVDT reads NaN: a sensor trip
        wait_status(client, lambda s: s["phase"] in ("stopped", "fault"), 10.0, "the sensor trip")
        faults.clear()
        time.sleep(0.2)
        assert status(client)["phase"] in ("stopped", "fault")      # latched though the reading is back
        worker.kill()
        worker.drop_connections()
        worker.start()
        client = worker.connect()
        events = EventLog(client)
        beat = worker.heartbeat()
        beat.wait_beats(1)
        assert events.wait("restarted", 5.0)["unclean"] is True
        st = status(client)
        assert st["phase"] != "idle" and st["fault"], st
        assert st["restarted"]["unclean"] is True and st["restarted"]["reason"], st
        assert any("sensor" in t for t in st["restarted"]["latched"]), st
        held = probe.command()
        error = refused(client, "move", pose=[0.0005, 0, 0, 0, 0, 0], settings=SHORT)
        assert error.code in ("fault", "stopped"), error
        time.sleep(0.3)
        assert (probe.command() == held).all() or abs(probe.command() - held).max() < 2e-5
        assert probe.pressure_code() <= 1, "a restarted worker comes up at low pressure at most"
        # the operator resets; then a pressure rise and motion work again
        client.call("fault_reset")
        client.call("pressure", state="high")
        started = client.call("move", pose=[0.0005, 0, 0, 0, 0, 0], settings=SHORT)
        assert started["started"] == "move"
        wait_status(client, lambda s: s["phase"] == "idle" and s["steps"] >= 1, 20.0, "the move")
    finally:
        faults.close()
        probe.close()


def test_a_clean_restart_with_nothing_latched_comes_up_idle(worker):
    client, _events, _beat = _ready(worker)
    assert client.call("shutdown") == {"stopping": True}
    worker.wait_exit()
    worker.drop_connections()
    worker.start()
    client = worker.connect()
    st = status(client)
    assert st["phase"] == "idle" and not st["fault"] and st["restarted"]["unclean"] is False, st
