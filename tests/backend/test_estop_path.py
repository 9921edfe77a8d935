"""E-stop's own path and the transport limits, on the whole backend under uvicorn.

- an e-stop (REST and websocket) reaches the worker while every thread of the
  shared threadpool is blocked (as 120 wrong logins or 200 history requests once
  held them): it never waits for a threadpool token;
- with the database write-locked by another connection, the e-stop's and the
  fault reset's answers (REST and websocket) come at once: the session from the
  cache, the control holder read (WAL readers do not wait), the audit after the
  lock is gone;
- an oversized body is 413 and an oversized websocket message closes 1009,
  and neither touches the worker link;
- a ``?token=`` never appears in uvicorn's access or error log.
"""

from __future__ import annotations

import contextlib
import json
import logging
import sqlite3
import threading
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.services import control as control_service
from control_worker.worker.service import PHASE_CODES
from control_worker.worker.shared_state import SharedStateReader

THREADPOOL_TOKENS = 40          # anyio's default limiter, which sync routes and dependencies share
PROMPT_S = 0.6                  # an answer that waits on nothing (the audit's old wait alone was 1 s)
LOCK_HELD_S = 4.0               # the lock's longest hold: answers that wait for it end too


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("api-estop") / "data", live=True) as api:
        yield api


def _phase(api) -> int:
    reader = SharedStateReader.attach(api.settings.shm_name)
    try:
        return int(reader.snapshot()["phase"])
    finally:
        reader.close()


def _rearm(api) -> None:
    """After an e-stop (pressure is off): reset, so the next e-stop is seen."""
    api.give_control("admin")
    api.command("fault_reset", "admin")
    api.wait_status(lambda s: s["phase"] == "idle", 10.0, "the reset")


def test_estop_does_not_wait_behind_a_full_threadpool(api, monkeypatch):
    gate, lock = threading.Event(), threading.Lock()
    blocked = [0]
    original_holder = control_service.holder

    def held_up_holder(session):
        with lock:
            blocked[0] += 1
        gate.wait(30.0)
        return original_holder(session)

    _rearm(api)
    monkeypatch.setattr(control_service, "holder", held_up_holder)
    token = api.tokens["viewer1"]
    hogs = [threading.Thread(target=lambda: httpx.get(f"{api.server.base_url}/api/control", timeout=40,
                                                      headers={"Authorization": f"Bearer {token}"}))
            for _ in range(THREADPOOL_TOKENS + 10)]
    try:
        for hog in hogs:
            hog.start()
        # some block in the route, the others in their dependencies waiting for a database
        # connection (the pool holds 15): either way each holds a threadpool token
        wait_until(lambda: blocked[0] >= 10, 20.0, message="requests to block")
        time.sleep(1.0)
        # REST: the answer comes while every threadpool token is taken
        reply = httpx.post(f"{api.server.base_url}/api/commands/estop", headers=api.h("operator2"), timeout=10)
        assert reply.status_code == 200 and reply.json()["result"] == {"estop": True}, reply.text
        assert _phase(api) == PHASE_CODES["e-stop"] or wait_until(
            lambda: _phase(api) == PHASE_CODES["e-stop"], 10.0, message="the e-stop phase")
        assert not gate.is_set()                                                # still all held
        # the websocket, opened and used while the pool is still full
        with connect(f"{api.server.ws_url}/ws/commands", additional_headers=api.h("operator1"),
                     open_timeout=10, ping_interval=None) as ws:
            ws.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "estop"}))
            assert json.loads(ws.recv(timeout=10)) == {"jsonrpc": "2.0", "id": 1, "result": {"estop": True}}
        assert not gate.is_set()
    finally:
        gate.set()
        for hog in hogs:
            hog.join(45)
    monkeypatch.undo()
    _rearm(api)


@contextlib.contextmanager
def _write_locked(api, at_most_s: float):
    """Another connection holds the database's write lock (readers go on, writers wait)
    until the block ends, or ``at_most_s`` has passed."""
    db = sqlite3.connect(api.settings.database_path, timeout=30, isolation_level=None, check_same_thread=False)
    db.execute("BEGIN EXCLUSIVE")
    guard = threading.Lock()

    def release():
        with guard:
            if db.in_transaction:
                db.execute("ROLLBACK")

    timer = threading.Timer(at_most_s, release)
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
        release()
        db.close()


def _timed(call):
    start = time.perf_counter()
    return call(), time.perf_counter() - start


def test_estop_and_fault_reset_answer_at_once_while_the_database_is_locked(api):
    _rearm(api)                                                  # the admin holds control
    base = api.server.base_url
    ids_before = {e["id"] for e in api.get("/api/events", params={"kind": "command"}).json()}
    with _write_locked(api, LOCK_HELD_S):
        stop, stop_s = _timed(lambda: httpx.post(f"{base}/api/commands/estop", headers=api.h("operator2"),
                                                 timeout=10))
        assert stop.status_code == 200 and stop.json()["result"] == {"estop": True}, stop.text
        wait_until(lambda: _phase(api) == PHASE_CODES["e-stop"], 5.0, message="the e-stop phase")
        refused, _ = _timed(lambda: httpx.post(f"{base}/api/commands/fault_reset", headers=api.h("operator2"),
                                               timeout=10))
        assert refused.status_code == 409, refused.text            # not the holder of control
        reset, reset_s = _timed(lambda: httpx.post(f"{base}/api/commands/fault_reset", headers=api.h("admin"),
                                                   timeout=10))
        assert reset.status_code == 200, reset.text
        with connect(f"{api.server.ws_url}/ws/commands", additional_headers=api.h("admin"),
                     open_timeout=10, ping_interval=None) as ws:
            ws.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "estop"}))
            (rpc_stop, rpc_stop_s) = _timed(lambda: json.loads(ws.recv(timeout=10)))
            wait_until(lambda: _phase(api) == PHASE_CODES["e-stop"], 5.0, message="the e-stop phase")
            ws.send(json.dumps({"jsonrpc": "2.0", "id": 2, "method": "fault_reset", "params": {}}))
            (rpc_reset, rpc_reset_s) = _timed(lambda: json.loads(ws.recv(timeout=10)))
        assert rpc_stop == {"jsonrpc": "2.0", "id": 1, "result": {"estop": True}}
        assert "result" in rpc_reset and rpc_reset["id"] == 2, rpc_reset
        times = {"estop": stop_s, "fault_reset": reset_s, "rpc estop": rpc_stop_s, "rpc fault_reset": rpc_reset_s}
        assert max(times.values()) < PROMPT_S, times
    # the audit follows once the lock is gone: one event for each command that reached the worker
    wanted = ["admin: fault_reset", "admin: estop", "admin: fault_reset", "operator2: estop"]

    def audited():
        events = api.get("/api/events", params={"kind": "command"}).json()
        return [e["message"] for e in events if e["id"] not in ids_before] == wanted

    wait_until(audited, 10.0, message="the audit events")
    assert api.status()["phase"] == "idle"


def test_estop_is_refused_below_the_operator_role_and_without_a_session(api):
    assert api.post("/api/commands/estop", "viewer1").status_code == 403
    assert api.post("/api/commands/estop", None).status_code == 401
    assert api.http.post("/api/commands/estop", headers={"Authorization": "Bearer nobody"}).status_code == 401
    assert _phase(api) != PHASE_CODES["e-stop"]


def test_oversized_bodies_and_messages_are_refused_and_the_worker_link_stays(api):
    link = api.app.state.bridge.client
    oversized = api.post("/api/commands/status", "viewer1", json={"pad": "x" * (1 << 20)})
    assert oversized.status_code == 413, oversized.text

    def chunks():
        yield b'{"pad": "'
        for _ in range(32):
            yield b"x" * 4096
        yield b'"}'

    chunked = api.http.post("/api/commands/status", headers={**api.h("viewer1"), "content-type": "application/json"},
                            content=chunks())
    assert chunked.status_code == 413, chunked.text
    with connect(f"{api.server.ws_url}/ws/commands", additional_headers=api.h("viewer1"), open_timeout=10,
                 ping_interval=None, max_size=None) as ws:
        ws.send(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "status", "params": {"pad": "x" * (100 << 10)}}))
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    assert api.app.state.bridge.client is link and link.connected        # never dropped
    assert "phase" in api.status()


class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())


def test_a_query_token_never_reaches_the_log(api):
    records = _Records()
    loggers = [logging.getLogger(name) for name in ("uvicorn.access", "uvicorn.error")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.INFO)
        logger.addHandler(records)
    token = api.tokens["viewer1"]
    try:
        with connect(f"{api.server.ws_url}/ws/telemetry?token={token}", open_timeout=10, ping_interval=None) as ws:
            ws.send(json.dumps({"signals": ["time"], "rate_hz": 10, "history_s": 0}))
            assert json.loads(ws.recv(timeout=10))["type"] == "history"
        assert api.http.get(f"/api/health?token={token}").status_code == 200
        wait_until(lambda: any("/api/health" in line for line in records.lines), 5.0,
                   message="the access log line")
        wait_until(lambda: any("/ws/telemetry" in line for line in records.lines), 5.0,
                   message="the websocket log line")
    finally:
        for logger, level in zip(loggers, levels):
            logger.removeHandler(records)
            logger.setLevel(level)
    assert not [line for line in records.lines if token in line], records.lines
    assert any("token=[redacted]" in line for line in records.lines), records.lines
