"""The thread that restarts the control worker survives a failed restart."""

from __future__ import annotations

import threading
import time

from backend.core.config import Settings
from backend.runtime import supervisor as supervisor_module
from backend.runtime.supervisor import WorkerSupervisor


class FakeProcess:
    pid = 4242

    def __init__(self, returncode: int | None):
        self.returncode = returncode

    def poll(self) -> int | None:
        return self.returncode


def test_a_failed_restart_is_reported_and_tried_again(tmp_path, monkeypatch):
    monkeypatch.setattr(supervisor_module, "RESTART_BACKOFF_S", 0.01)
    supervisor = WorkerSupervisor(Settings(data_dir=tmp_path))
    supervisor.process = FakeProcess(returncode=-9)           # the worker was killed
    spawns = []

    def spawn():
        spawns.append(time.monotonic())
        if len(spawns) == 1:
            raise OSError(28, "No space left on device")       # opening worker.log on a full disk
        supervisor.process = FakeProcess(returncode=None)     # running again

    monkeypatch.setattr(supervisor, "_spawn", spawn)
    watcher = threading.Thread(target=supervisor._watch, daemon=True)
    watcher.start()
    deadline = time.monotonic() + 20
    while len(spawns) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        assert len(spawns) == 2, "the watcher stopped after the failed restart"
        assert watcher.is_alive()
        assert supervisor.last_error == "OSError: [Errno 28] No space left on device"
        assert supervisor.state == "running" and supervisor.restarts == 2
    finally:
        supervisor._stopping.set()
        watcher.join(timeout=5)
    assert not watcher.is_alive()


def test_a_clean_exit_is_not_restarted(tmp_path, monkeypatch):
    supervisor = WorkerSupervisor(Settings(data_dir=tmp_path))
    supervisor.process = FakeProcess(returncode=0)
    monkeypatch.setattr(supervisor, "_spawn", lambda: (_ for _ in ()).throw(AssertionError("restarted")))
    supervisor._watch()                                       # returns at once
    assert supervisor.restarts == 0 and supervisor.last_error is None
