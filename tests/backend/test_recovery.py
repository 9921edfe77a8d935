"""Start-up with a damaged database, atomic files, session purge and idle
timeout, an owner-only database file."""

from __future__ import annotations

import os
import stat
import subprocess
import sys
import time
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from api_fixtures import clean_up, leftovers
from backend.app import create_app
from backend.core.files import write_atomic
from backend.db.models import LoginSession, utcnow
from backend.db.session import upgrade_to_head
from backend.services import auth
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker, settings_in

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _damaged_database(settings) -> None:
    """A migrated database whose pages after the first are overwritten with garbage."""
    settings.data_dir.mkdir(parents=True)
    upgrade_to_head(settings.database_url)
    path = settings.database_path
    size = path.stat().st_size
    with open(path, "r+b") as handle:
        handle.seek(4096)
        handle.write(b"\xa5" * (size - 4096))


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


# ---- a damaged database ------------------------------------------------------------------------
def test_a_damaged_database_stops_the_start_before_any_process(tmp_path):
    settings = settings_in(tmp_path / "data", worker_clock="realtime")
    _damaged_database(settings)
    app = create_app(settings)                     # would start the worker and the plant
    try:
        with pytest.raises(Exception) as failure:
            with TestClient(app):
                pass
        message = str(failure.value)
        assert str(settings.database_path) in message
        assert "damaged" in message and "backup" in message and "move it aside" in message
        assert not any(leftovers(settings).values())
    finally:
        clean_up(settings)


def test_a_start_that_fails_after_spawning_stops_the_worker_and_plant(tmp_path, monkeypatch):
    from backend.services import runs

    def fails(session):
        raise RuntimeError("the database failed half-way through the start")

    monkeypatch.setattr(runs, "interrupt_open_runs", fails)
    settings = settings_in(tmp_path / "data", worker_clock="realtime")
    try:
        with pytest.raises(RuntimeError, match="half-way"):
            with TestClient(create_app(settings)):
                pass
        found = clean_up(settings)
        assert not any(found.values()), f"left running after a failed start: {found}"
    finally:
        clean_up(settings)


def test_serve_says_what_to_do_with_a_damaged_database(tmp_path):
    settings = settings_in(tmp_path / "data")
    _damaged_database(settings)
    result = subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(settings.data_dir),
                             "--port", "1"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert result.returncode == 2
    assert "damaged" in result.stderr and "Restore it from a backup" in result.stderr
    assert "Traceback" not in result.stderr
    assert not any(leftovers(settings).values())


# ---- files -------------------------------------------------------------------------------------
def test_files_are_replaced_atomically(tmp_path, monkeypatch):
    path = tmp_path / "worker-config.json"
    write_atomic(path, '{"old": true}')
    assert path.read_text() == '{"old": true}' and _mode(path) == 0o600

    def power_cut(source, target):
        raise OSError("power cut before the rename")

    monkeypatch.setattr(os, "replace", power_cut)
    with pytest.raises(OSError, match="power cut"):
        write_atomic(path, '{"new": true}')
    assert path.read_text() == '{"old": true}'          # the old content, whole
    assert os.listdir(tmp_path) == ["worker-config.json"]   # no temporary left behind
    monkeypatch.undo()
    write_atomic(path, b'{"new": true}')
    assert path.read_text() == '{"new": true}'


def test_the_database_and_its_side_files_are_owner_only(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    database = settings_in(data).database_path
    database.touch(mode=0o644)
    os.chmod(database, 0o644)                        # a file from before: readable by everyone
    with app_without_worker(data) as client:
        assert client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD}).status_code == 200
        for path in (database, database.with_name(database.name + "-wal"), database.with_name(database.name + "-shm")):
            assert _mode(path) == 0o600, path


# ---- sessions ----------------------------------------------------------------------------------
def _token(client) -> str:
    response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
    client.cookies.clear()
    return response.json()["token"]


def _age_sessions(client, **columns) -> None:
    with client.app.state.sessionmaker() as session:
        session.execute(update(LoginSession).values(**columns))
        session.commit()


def test_an_idle_session_ends(tmp_path):
    with app_without_worker(tmp_path / "data", session_idle_minutes=30) as client:
        token = _token(client)
        headers = {"Authorization": f"Bearer {token}"}
        assert client.get("/api/auth/me", headers=headers).status_code == 200
        _age_sessions(client, last_seen=utcnow() - timedelta(minutes=29))
        assert client.get("/api/auth/me", headers=headers).status_code == 200     # used: last_seen now
        _age_sessions(client, last_seen=utcnow() - timedelta(minutes=31))
        assert client.get("/api/auth/me", headers=headers).status_code == 401


def test_activity_keeps_a_session_alive_past_the_idle_timeout(tmp_path):
    with app_without_worker(tmp_path / "data") as client:
        token = _token(client)
        with client.app.state.sessionmaker() as session:
            start = session.scalars(select(LoginSession)).one().created_at
            idle = timedelta(minutes=30)
            for minutes in (10, 20, 30, 40, 50, 60):
                assert auth.resolve(session, token, now=start + timedelta(minutes=minutes), idle_timeout=idle)
            assert auth.resolve(session, token, now=start + timedelta(minutes=91), idle_timeout=idle) is None


def test_ended_sessions_are_purged_periodically(tmp_path):
    with app_without_worker(tmp_path / "data", session_purge_interval_s=0.05) as client:
        _token(client)
        _token(client)
        _token(client)
        with client.app.state.sessionmaker() as session:
            first, second, third = session.scalars(select(LoginSession.id).order_by(LoginSession.id))
            session.execute(update(LoginSession).where(LoginSession.id == first)
                            .values(expires_at=utcnow() - timedelta(seconds=1)))
            session.execute(update(LoginSession).where(LoginSession.id == second)
                            .values(last_seen=utcnow() - timedelta(hours=1)))
            session.commit()
        deadline = time.monotonic() + 10
        while True:
            with client.app.state.sessionmaker() as session:
                remaining = list(session.scalars(select(LoginSession.id)))
            if len(remaining) == 1 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert remaining == [third]
