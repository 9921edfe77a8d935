"""A background task that fails is logged, restarted with back-off and
reported by /api/health, with the data folder's free disk space."""

from __future__ import annotations

import asyncio
import logging
import sqlite3
import time

import pytest

from backend.runtime import disk_space
from backend.runtime.tasks import BackgroundTasks, SupervisedTask
from backend_app_fixtures import app_without_worker, settings_in


def test_a_failing_task_is_logged_and_restarted(caplog):
    calls = []

    async def archive_once_disk_full():
        calls.append(1)
        if len(calls) == 1:
            raise sqlite3.OperationalError("database or disk is full")
        await asyncio.Event().wait()                  # then runs on, as a healthy task does

    async def scenario():
        task = SupervisedTask("archive", archive_once_disk_full, backoff_s=0.01)
        task.start()
        for _ in range(500):
            await asyncio.sleep(0.01)
            if task.restarts:
                break
        report = task.report()
        await task.stop()
        return report

    with caplog.at_level(logging.ERROR, logger="backend.runtime.tasks"):
        report = asyncio.run(scenario())
    assert len(calls) == 2
    assert report["state"] == "running" and report["restarts"] == 1
    assert report["last_error"] == "OperationalError: database or disk is full"
    assert report["last_error_at"] is not None
    assert "background task 'archive' failed" in caplog.text and "disk is full" in caplog.text


def test_the_back_off_doubles_up_to_its_cap():
    delays = []

    async def always_fails():
        delays.append(time.monotonic())
        raise OSError("no")

    async def scenario():
        task = SupervisedTask("x", always_fails, backoff_s=0.02, max_backoff_s=0.08)
        task.start()
        while len(delays) < 6:
            await asyncio.sleep(0.01)
        await task.stop()
        return task

    task = asyncio.run(scenario())
    gaps = [b - a for a, b in zip(delays, delays[1:])]
    assert gaps[0] >= 0.02 and gaps[1] >= 0.04 and gaps[2] >= 0.08
    assert task.state == "stopped" and task.restarts >= 5


def test_task_names_are_unique():
    async def scenario():
        tasks = BackgroundTasks()
        tasks.start("a", asyncio.Event().wait)
        with pytest.raises(ValueError, match="exists already"):
            tasks.start("a", asyncio.Event().wait)
        await tasks.stop()

    asyncio.run(scenario())


def test_health_reports_every_task_and_the_disk(tmp_path):
    with app_without_worker(tmp_path / "data") as client:
        health = client.get("/api/health").json()
        assert set(health["tasks"]) == {"telemetry", "archive", "session-purge", "control-watch", "disk-space"}
        assert all(task["state"] == "running" for task in health["tasks"].values())
        assert health["disk"]["free_bytes"] > 0 and health["disk"]["low"] is False

        async def broken():
            raise sqlite3.OperationalError("database or disk is full")

        client.portal.call(lambda: _start(client.app.state.background, broken))
        deadline = time.monotonic() + 10
        while client.get("/api/health").json()["tasks"]["broken"]["last_error"] is None:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        health = client.get("/api/health").json()
        assert health["status"] == "degraded"
        assert health["tasks"]["broken"]["state"] == "backing-off"
        assert "disk is full" in health["tasks"]["broken"]["last_error"]


async def _start(background, run) -> None:
    background.start("broken", run, backoff_s=30.0)


def test_low_disk_space_degrades_health_and_is_logged(tmp_path, caplog):
    with app_without_worker(tmp_path / "data", low_disk_free_bytes=2**62) as client:
        health = client.get("/api/health").json()
        assert health["disk"]["low"] is True and health["status"] == "degraded"
    settings = settings_in(tmp_path / "data", low_disk_free_fraction=0.999999)
    assert disk_space.measure(settings).low

    async def one_check():
        task = asyncio.create_task(disk_space.watch(settings, period_s=10.0))
        await asyncio.sleep(0.5)
        task.cancel()

    with caplog.at_level(logging.WARNING, logger="backend.runtime.disk_space"):
        asyncio.run(one_check())
    assert "low disk space" in caplog.text
