"""Background tasks that do not die silently.

Each long-running coroutine of the backend (telemetry reader, archive, session
purge, disk watch) runs under :class:`SupervisedTask`: an exception is logged
with its traceback, counted and kept as ``last_error``, and the coroutine is
started again after a back-off that doubles from ``RESTART_BACKOFF_S`` up to
``MAX_RESTART_BACKOFF_S`` (and starts afresh once a run lasted longer than the
longest back-off). ``/api/health`` reports every task from
:meth:`BackgroundTasks.report`.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from datetime import datetime

from backend.db.models import utcnow

log = logging.getLogger(__name__)
RESTART_BACKOFF_S = 1.0
MAX_RESTART_BACKOFF_S = 60.0
MAX_ERROR_CHARS = 500


class SupervisedTask:
    """One coroutine function, run again whenever it fails.

    Parameters
    ----------
    name : str
        How logs and ``/api/health`` call it.
    run : callable
        An async function of no arguments; it is meant to run until cancelled.
    """

    def __init__(self, name: str, run: Callable[[], Awaitable[None]],
                 backoff_s: float = RESTART_BACKOFF_S, max_backoff_s: float = MAX_RESTART_BACKOFF_S):
        self.name = name
        self.run = run
        self.backoff_s = backoff_s
        self.max_backoff_s = max_backoff_s
        self.state = "not-started"
        self.restarts = 0
        self.last_error: str | None = None
        self.last_error_at: datetime | None = None
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.create_task(self._supervise(), name=self.name)

    async def _supervise(self) -> None:
        delay = self.backoff_s
        while True:
            self.state = "running"
            started = time.monotonic()
            try:
                await self.run()
            except asyncio.CancelledError:
                self.state = "stopped"
                raise
            except Exception as exc:  # noqa: BLE001 - any failure is logged and retried
                self.last_error = f"{type(exc).__name__}: {exc}"[:MAX_ERROR_CHARS]
                self.last_error_at = utcnow()
                if time.monotonic() - started > self.max_backoff_s:
                    delay = self.backoff_s         # it had been working: a fresh back-off
                log.exception("background task %r failed; restarting in %.0f s", self.name, delay)
            else:
                self.state = "finished"
                log.warning("background task %r returned; it is not restarted", self.name)
                return
            self.state = "backing-off"
            await asyncio.sleep(delay)
            delay = min(self.max_backoff_s, delay * 2)
            self.restarts += 1

    async def stop(self) -> None:
        """Cancel the task and wait for it to end."""
        if self._task is None:
            return
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        self.state = "stopped"

    def report(self) -> dict:
        """``state``, ``restarts``, ``last_error`` and ``last_error_at`` (ISO 8601 or None)."""
        return {"state": self.state, "restarts": self.restarts, "last_error": self.last_error,
                "last_error_at": None if self.last_error_at is None else self.last_error_at.isoformat()}


class BackgroundTasks:
    """The backend's supervised tasks, by name."""

    def __init__(self):
        self.tasks: dict[str, SupervisedTask] = {}

    def start(self, name: str, run: Callable[[], Awaitable[None]], **backoff) -> SupervisedTask:
        """Start ``run`` under supervision as ``name`` (names are unique)."""
        if name in self.tasks:
            raise ValueError(f"a background task {name!r} exists already")
        task = self.tasks[name] = SupervisedTask(name, run, **backoff)
        task.start()
        return task

    async def stop(self) -> None:
        """Stop every task, the last started first."""
        for task in reversed(list(self.tasks.values())):
            await task.stop()

    @property
    def healthy(self) -> bool:
        """Every task is running."""
        return all(task.state == "running" for task in self.tasks.values())

    def report(self) -> dict[str, dict]:
        return {name: task.report() for name, task in self.tasks.items()}
