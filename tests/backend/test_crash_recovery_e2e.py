"""The backend's crash-recovery path with real processes.

1. The backend (``lbcb-om serve``) is killed with ``kill -9`` while the worker's
   journal holds steps that are journaled but not acknowledged
   (``last_seq > acked_seq``): the database is write-locked by another
   connection, as a backup or an analyst's tool would hold it, so the bridge
   cannot store them (and, its heartbeats going on, the worker runs the whole
   playlist meanwhile). After the restart every step is in SQLite exactly once.
2. A store that fails once (before its write, or after its commit) is
   redelivered: stored exactly once, nothing lost.
3. A worker killed with ``kill -9`` is restarted by the supervisor
   (``restarts == 1``); meanwhile the plant holds the box, no command reaches
   it, and ``/api/health`` says the worker is down.

Every wait polls with a generous deadline; nothing asserts a wall-clock figure.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import sqlite3
import threading
import time

import numpy as np
import pytest
from api_fixtures import running_app, wait_until
from sqlalchemy.exc import OperationalError
from test_bridge import FakeWorker
from test_serve_e2e import SHORT, Server, _command, _kill_leftovers, _prepare, _wait_status

from backend.runtime.bridge import WorkerBridge
from backend.services import steps
from control_worker.hardware import plant_link
from control_worker.worker.client import WorkerClient
from control_worker.worker.config import WorkerConfig


def _stored_seqs(database_path) -> list[int]:
    """Every step's journal seq in SQLite, duplicates included, in order."""
    with contextlib.closing(sqlite3.connect(database_path, timeout=30)) as db:
        return [seq for (seq,) in db.execute("SELECT journal_seq FROM steps ORDER BY journal_seq")]


def _journal(worker: WorkerClient) -> dict:
    """The worker's journal as its status reports it: ``last_seq``, ``acked_seq``, ..."""
    return worker.call("status", timeout_s=10)["journal"]


def _acked_on_disk(journal_dir) -> int:
    """The acknowledged seq in the journal's ``acked`` file (absent: 0)."""
    path = journal_dir / "acked"
    return int(path.read_text()) if path.exists() else 0


@contextlib.contextmanager
def _write_locked(database_path):
    """Hold SQLite's write lock on the database (readers go on; writers wait)."""
    db = sqlite3.connect(database_path, timeout=30, isolation_level=None)
    try:
        db.execute("BEGIN IMMEDIATE")
        yield
        db.execute("ROLLBACK")
    finally:
        db.close()


@pytest.fixture
def server(tmp_path):
    srv = Server(tmp_path / "data")
    srv.data_dir.mkdir()
    # short ramp-holds for the playlist (~1 s per step on the real-time clock)
    config = WorkerConfig(ramp_hold={**WorkerConfig().ramp_hold.model_dump(), **SHORT})
    srv.settings.worker_config_path.write_text(config.model_dump_json())
    yield srv
    srv.stop()
    _kill_leftovers(srv.settings)


# ---- 1. kill -9 of the backend with steps journaled but not acknowledged -----------------------------
def test_backend_killed_with_unacknowledged_steps_stores_each_once(server):
    server.start()
    client = server.client()
    run_id = _prepare(client)
    database = server.settings.database_path
    worker = WorkerClient(server.settings.socket_path, connect_timeout_s=10)   # the journal, from the worker
    try:
        before = _journal(worker)
        assert before["last_seq"] == before["acked_seq"]
        targets = [{"target": [x, 0, 0, 0, 0, 0]} for x in (0.2e-3, 0.4e-3, 0.6e-3)]
        _command(client, "playlist", targets=targets)
        with _write_locked(database):
            # The bridge cannot store, so it acknowledges nothing from here to the kill.
            done = wait_until(lambda: (j := _journal(worker))["last_seq"] == before["last_seq"] + len(targets)
                              and j, 60.0, 0.1, "the playlist's steps in the journal")
            # the bridge's heartbeats went on while it waited for the database
            status = worker.call("status", timeout_s=10)
            assert not status["watchdog_holding"] and status["interruptions"] == 0
            assert done["acked_seq"] < done["last_seq"]                 # at the moment of the kill
            server.kill9()
        at_restart = _journal(worker)
        assert at_restart["acked_seq"] == done["acked_seq"] < at_restart["last_seq"] == done["last_seq"]
        assert _acked_on_disk(server.settings.journal_dir) == at_restart["acked_seq"]
    finally:
        worker.close()
    server.start()                 # adopts the worker; the unacknowledged steps come again
    client = server.client()
    last = at_restart["last_seq"]
    _wait_status(client, lambda s: s["journal"]["acked_seq"] == last, timeout_s=60)
    assert _stored_seqs(database) == list(range(1, last + 1))         # no gap, none twice
    page = client.get(f"/api/runs/{run_id}/steps", params={"limit": 100}).json()
    assert [item["journal_seq"] for item in page["items"]] == list(range(1, last + 1))
    assert client.get(f"/api/runs/{run_id}").json()["exit_status"] is None


def test_heartbeats_go_on_while_a_store_waits(tmp_path):
    """The bridge against a fake worker: a store blocked (as on a locked database)
    does not stop the heartbeats, so the worker's watchdog does not hold the box."""
    socket_path = str(tmp_path / "worker.sock")
    worker = FakeWorker(socket_path, acked_seq=0, first_events=[])
    storing, release = threading.Event(), threading.Event()

    def store(entry):
        storing.set()
        assert release.wait(60), "the test never released the store"

    bridge = WorkerBridge(socket_path, store, heartbeat_period_s=0.05)
    bridge.start()
    try:
        wait_until(lambda: bridge.connected and "heartbeat" in worker.requests, 30.0, message="the connection")
        worker.push({"event": "step", "data": {"seq": 1, "record": {"n": 1}}})
        wait_until(storing.is_set, 30.0, message="the store to be called")
        beats = worker.requests.count("heartbeat")
        wait_until(lambda: worker.requests.count("heartbeat") >= beats + 3, 30.0,
                   message="heartbeats while the store waits")
        assert worker.acks == []                                  # nothing acknowledged before it is stored
        release.set()
        wait_until(lambda: worker.acks == [1], 30.0, message="the ack once stored")
    finally:
        release.set()
        bridge.stop()
        worker.close()


# ---- 2. a store that fails once is redelivered ----------------------------------------------------
class FailsOnce:
    """``steps.store_journal_entry`` that fails once at two seqs: before its write
    (SQLite's "database is locked"), and after its commit (the step is stored, but
    the bridge never hears so)."""

    def __init__(self, store, before_write: int, after_commit: int):
        self.store, self.before_write, self.after_commit = store, before_write, after_commit
        self.calls: list[int] = []          # the seq of every call, in order
        self.failed: list[str] = []

    def __call__(self, session, run_id: int, entry: dict, **where) -> bool:
        seq = int(entry["seq"])
        self.calls.append(seq)
        if seq == self.before_write and "before-write" not in self.failed:
            self.failed.append("before-write")
            raise OperationalError("INSERT INTO steps ...", {}, sqlite3.OperationalError("database is locked"))
        stored = self.store(session, run_id, entry, **where)
        if seq == self.after_commit and "after-commit" not in self.failed:
            self.failed.append("after-commit")
            raise OperationalError("COMMIT", {}, sqlite3.OperationalError("disk I/O error"))
        return stored


def _acknowledged(api, seq: int) -> bool:
    """Idle with ``seq`` acknowledged; False while the bridge reconnects (status is then a 503)."""
    response = api.command("status", expect=None)
    if response.status_code == 503:
        return False
    assert response.status_code == 200, response.text
    status = response.json()["result"]
    return status["phase"] == "idle" and status["journal"]["acked_seq"] >= seq


def test_a_store_that_fails_once_is_redelivered_and_stored_once(tmp_path, monkeypatch):
    with running_app(tmp_path / "data") as api:
        api.ready()
        run = api.post("/api/runs", json={"specimen_notes": "a store fails", "specimen_name": "RC pier"})
        assert run.status_code == 201, run.text
        first = api.status()["journal"]["last_seq"] + 1
        store = FailsOnce(steps.store_journal_entry, before_write=first, after_commit=first + 1)
        monkeypatch.setattr(steps, "store_journal_entry", store)
        xs = (0.2e-3, 0.4e-3, 0.6e-3)
        for seq, x in enumerate(xs, first):
            api.command("step", target=[x, 0, 0, 0, 0, 0], settings=SHORT)
            wait_until(functools.partial(_acknowledged, api, seq), 60.0, 0.1, f"step {seq} to be acknowledged")
        assert store.failed == ["before-write", "after-commit"]
        assert store.calls.count(first) == 2                     # failed, then redelivered and stored
        assert store.calls.count(first + 1) >= 2                 # redelivered although stored
        last = first + len(xs) - 1
        assert api.status()["journal"]["acked_seq"] == last
        assert _stored_seqs(api.settings.database_path) == list(range(1, last + 1))    # no gap, none twice
        page = api.get(f"/api/runs/{run.json()['id']}/steps", params={"limit": 100}).json()
        assert [(i["journal_seq"], i["target"][0]) for i in page["items"]] == list(
            zip(range(first, last + 1), xs, strict=True))


# ---- 3. a killed worker is restarted; the box holds meanwhile ---------------------------------------
class PlantView:
    """Read-only view of the plant link: what the box does whoever commands it."""

    def __init__(self, link: str):
        self._shm, self.values = plant_link.attach(link)

    def reading(self) -> np.ndarray:
        """[strokes 6 (m), forces 6 (N), servo errors 6 (m), pressure code, plant time (s)]."""
        out = plant_link.read_consistent(self.values, 24, slice(25, 45), budget_s=0.5)
        assert out is not None, "no consistent plant reading in 0.5 s"
        return out

    def command(self) -> tuple[float, np.ndarray]:
        """The command sequence (counts the worker's writes) and the actuator command held (m)."""
        seq = float(self.values[8])
        out = plant_link.read_consistent(self.values, 8, slice(9, 15), budget_s=0.5)
        assert out is not None, "no consistent plant command in 0.5 s"
        return seq, out

    def strokes_over(self, duration_s: float) -> np.ndarray:
        """The strokes (n, 6), m, read every 2 ms for ``duration_s`` of wall time."""
        rows, deadline = [], time.monotonic() + duration_s
        while time.monotonic() < deadline:
            rows.append(self.reading()[0:6])
            time.sleep(0.002)
        return np.array(rows)

    def close(self) -> None:
        self.values = None
        self._shm.close()


def test_a_killed_worker_is_restarted_and_the_box_holds_meanwhile(tmp_path, monkeypatch):
    # the real-time clock: its plant is a process of its own, which outlives the worker
    with running_app(tmp_path / "data", worker_clock="realtime") as api:
        api.ready()
        api.step([1e-3, 0, 0, 0, 0, 0])               # off zero and loaded: a restart that moved it shows
        supervisor = api.app.state.supervisor
        plant = PlantView(supervisor.plant_link)
        # The supervisor's restart waits at a gate, so the test sees the worker down for as long as it looks.
        gate, spawn = threading.Event(), supervisor._spawn
        monkeypatch.setattr(supervisor, "_spawn", lambda: gate.wait(60) and spawn())
        killed_pid = api.status()["pid"]
        held = plant.strokes_over(0.3).mean(axis=0)
        try:
            os.kill(killed_pid, signal.SIGKILL)
            wait_until(lambda: supervisor.restarts == 1, 30.0, message="the supervisor to see the worker die")
            health = wait_until(lambda: (h := api.get("/api/health", None).json())["worker"]["connected"] is False
                                and h, 30.0, message="health to say the worker is down")
            assert health["status"] == "degraded" and health["worker"]["process"] == "exited (-9)"
            # A kill inside the worker's write of a command leaves its sequence odd: the plant holds
            # its last command, which nothing can read until the next worker closes the block.
            torn = plant.values[8] % 2 == 1
            seq_down, command_down = (float(plant.values[8]), None) if torn else plant.command()
            refused = api.command("jog", expect=503, actuator="X1", delta_m=1e-3)
            assert "worker" in refused.text
            strokes_down = plant.strokes_over(0.5)
            assert float(plant.values[8]) == seq_down, "a command reached the plant while the worker was down"
            assert np.abs(strokes_down - held).max() < 3e-5, "the box moved while the worker was down"
            assert int(plant.reading()[18]) == 2                  # still at high pressure
        finally:
            gate.set()
        health = wait_until(lambda: (h := api.get("/api/health", None).json())["worker"]["connected"]
                            and h["status"] == "ok" and h, 60.0, message="the restarted worker to connect")
        assert health["worker"]["restarts"] == 1 and health["worker"]["process"] == "running"
        # The restarted worker holds after an unclean exit: pressure lowered to low, a fault
        # to reset, and it says why.
        status = api.status()
        assert status["pid"] != killed_pid and status["phase"] == "fault" and status["pressure"] == "low"
        assert status["restarted"]["unclean"] is True and "restarted holding" in status["fault_reason"]
        if command_down is not None:
            assert np.allclose(status["command"], command_down, atol=1e-5)     # it adopted the held command
        wait_until(lambda: plant.command()[0] > seq_down, 30.0, message="the new worker to command the plant")
        # low pressure carries the load with a larger P-loop residual (~0.1 mm toward less load)
        moved = np.abs(plant.strokes_over(0.3).mean(axis=0) - held)
        assert moved.max() < 5e-4, f"the restart moved the strokes by {moved} m"     # the jog never ran
        plant.close()
