"""The telemetry hub's reader, shared by its reading task and a hybrid run's steps.

A hybrid run on the backend's box reads the worker's snapshot from another thread
through ``TelemetryHub.reader()``; when the worker restarts, whichever asks first
re-attaches and closes the old reader under the other. The reading task must live
through that (a closed reader says so, ``ReaderClosedError``; the task reads again
next period), and a thread holding the old reader must get that error, not a crash.
Nor may it die of the new worker's segment read before it is sized (empty).
"""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time

import pytest

from backend.runtime.telemetry import TelemetryHub
from control_worker.worker.shared_state import ReaderClosedError, SharedStateWriter


@pytest.fixture
def name():
    return f"lbcb-test-hub-{os.getpid()}-{time.monotonic_ns()}"


class Worker:
    """A writer publishing ``time`` = ``mark`` on a thread, as the worker's loop would."""

    def __init__(self, name: str, mark: float):
        self.writer = SharedStateWriter.create(name, capacity=16)
        self.mark, self.stop = mark, threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.stop.is_set():
            self.writer.publish({"time": self.mark})
            time.sleep(0.002)

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.writer.close()


async def _received(subscription, mark: float, timeout_s: float) -> bool:
    """Whether a sample with ``time`` = ``mark`` reaches ``subscription`` within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            message = await asyncio.wait_for(subscription.queue.get(), 0.5)
        except asyncio.TimeoutError:
            continue
        if json.loads(message)["values"]["time"] == mark:
            return True
    return False


def test_the_reading_task_lives_through_readers_closed_under_it_and_a_worker_restart(name):
    first = Worker(name, 1.0)
    hub = TelemetryHub(name, read_rate_hz=100.0)
    closing = threading.Event()

    def another_thread_re_attaching():          # what a hybrid step's re-attach does to the task's reader
        while not closing.is_set():
            reader = hub.reader()
            if reader is not None:
                reader.close()
            time.sleep(0.003)

    async def scenario():
        subscription = hub.subscribe(["time"], rate_hz=100.0)
        task = asyncio.ensure_future(hub.run())
        try:
            assert await _received(subscription, 1.0, 20.0)
            closer = threading.Thread(target=another_thread_re_attaching, daemon=True)
            closer.start()
            await asyncio.sleep(1.0)
            closing.set()
            closer.join(5)
            assert not task.done(), task.exception() if task.done() else None
            assert await _received(subscription, 1.0, 20.0)
            held = hub.reader()
            first.close()                       # the worker restarts: a new segment, the same name
            second = Worker(name, 2.0)
            try:
                assert await _received(subscription, 2.0, 30.0)       # the task re-attached by itself
                assert not task.done()
                with pytest.raises(ReaderClosedError):
                    held.snapshot()             # the reader it closed: says so, no TypeError
            finally:
                second.close()
        finally:
            task.cancel()
            hub.close()

    try:
        asyncio.run(scenario())
    finally:
        closing.set()
        first.close()


def test_a_segment_still_being_created_is_not_attached_and_the_task_goes_on(name):
    """A restarted worker creates its segment, then sizes it: read in between, it is empty."""
    from pathlib import Path

    segment = Path("/dev/shm") / name
    segment.touch()
    hub = TelemetryHub(name, read_rate_hz=100.0)

    async def scenario():
        task = asyncio.ensure_future(hub.run())
        await asyncio.sleep(0.5)
        assert not task.done(), task.exception() if task.done() else None
        task.cancel()

    try:
        assert hub.reader() is None
        asyncio.run(scenario())
    finally:
        segment.unlink()
        hub.close()
