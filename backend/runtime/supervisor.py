"""Start, watch and stop the control worker process (and its plant process).

The worker is restarted when it dies unexpectedly (a crash or a ``kill -9``),
after a short back-off; it then reattaches to the plant, which held its last
command meanwhile. A restart that fails (no disk space for its log, no
memory) is logged, kept as ``last_error`` for ``/api/health`` and tried again
with a back-off doubling up to ``MAX_RESTART_BACKOFF_S``: the watching thread
never ends on an error. On a normal stop the worker gets SIGTERM, then the
simulated plant process is stopped too.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time

from backend.core import scheduling
from backend.core.config import Settings
from control_worker.processes import pid_alive, terminate
from control_worker.simulation.plant_process import stop as stop_plant

log = logging.getLogger(__name__)
RESTART_BACKOFF_S = 1.0
MAX_RESTART_BACKOFF_S = 30.0
WATCH_PERIOD_S = 0.2


class WorkerSupervisor:
    """One box's worker. ``paths``: the box's socket, segment, journal, configuration and log
    (:func:`backend.runtime.station.box_paths`; box A's, today's one-box names, by default);
    ``station_args``: the worker's ``--station NAME --box ID`` in a station of several boxes."""

    def __init__(self, settings: Settings, paths=None, station_args: tuple[str, ...] = ()):
        from backend.runtime.station import box_paths

        self.settings = settings
        self.paths = paths or box_paths(settings, "A")
        self.station_args = tuple(station_args)
        self.process: subprocess.Popen | None = None
        self.adopted_pid: int | None = None
        self.restarts = 0
        self.last_error: str | None = None
        self.started_at: float | None = None    # when the running worker was spawned (epoch s); None: adopted
        self._spawn_pending = False
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def plant_link(self) -> str:
        return self.paths.plant_link

    def command(self) -> list[str]:
        s, p = self.settings, self.paths
        return [sys.executable, "-m", "control_worker", "--config", str(p.config_path),
                "--socket", p.socket_path, "--shm", p.shm_name, "--plant-link", self.plant_link,
                "--journal", str(p.journal_dir), "--clock", s.worker_clock, "--rate", str(s.worker_rate_hz),
                *self.station_args,
                *(() if scheduling.started_niceness is None else ("--niceness", str(scheduling.started_niceness)))]

    def start(self) -> bool:
        """Adopt a worker still running from a previous backend (a backend killed
        mid-run leaves its worker holding the box), or start one. True if adopted."""
        self.adopted_pid = self._running_worker()
        if self.adopted_pid is None:
            self._spawn()
        else:
            log.info("adopted the control worker already running, pid %d", self.adopted_pid)
        self._thread = threading.Thread(target=self._watch, daemon=True, name="worker-supervisor")
        self._thread.start()
        return self.adopted_pid is not None

    def _running_worker(self) -> int | None:
        from control_worker.worker.client import WorkerClient, WorkerError

        try:
            client = WorkerClient(self.paths.socket_path, connect_timeout_s=0.5)
        except OSError:
            return None
        try:
            return int(client.call("status", timeout_s=2.0)["pid"])
        except (WorkerError, TimeoutError, OSError, KeyError):
            return None
        finally:
            client.close()

    def _spawn(self) -> None:
        log_path = self.paths.log_path
        with open(log_path, "ab") as log_file:
            self.process = subprocess.Popen(self.command(), stdin=subprocess.DEVNULL,
                                            stdout=log_file, stderr=subprocess.STDOUT)
        self.started_at = time.time()
        log.info("control worker started, pid %d", self.process.pid)

    def _adopted_alive(self) -> bool:
        return pid_alive(self.adopted_pid)

    def _watch(self) -> None:
        backoff_s = RESTART_BACKOFF_S
        while not self._stopping.is_set():
            try:
                if not self._check():
                    return
            except Exception as exc:  # noqa: BLE001 - logged, reported and retried
                self.last_error = f"{type(exc).__name__}: {exc}"[:500]
                log.exception("could not restart the control worker; trying again in %.0f s", backoff_s)
                self._stopping.wait(backoff_s)
                backoff_s = min(MAX_RESTART_BACKOFF_S, 2 * backoff_s)
                continue
            backoff_s = RESTART_BACKOFF_S
            self._stopping.wait(WATCH_PERIOD_S)

    def _check(self) -> bool:
        """One look at the worker, restarting it if it died; False once it exited cleanly."""
        if self._spawn_pending:
            self._restart()
        elif self.adopted_pid is not None:
            if not self._adopted_alive():
                log.error("the adopted control worker died; starting a new one")
                self.adopted_pid = None
                self._restart()
        elif self.process is not None and self.process.poll() is not None:
            if self.process.returncode == 0:
                log.info("control worker stopped (status 0): it was told to; not restarting")
                return False
            log.error("control worker exited with status %s; restarting", self.process.returncode)
            self._stopping.wait(RESTART_BACKOFF_S)
            if not self._stopping.is_set():
                self._restart()
        return True

    def _restart(self) -> None:
        self._spawn_pending = True
        self.restarts += 1
        self._spawn()
        self._spawn_pending = False

    @property
    def pid(self) -> int | None:
        """The worker's process id (the adopted one, or the one spawned), None before a start."""
        if self.adopted_pid is not None:
            return self.adopted_pid
        return self.process.pid if self.process is not None else None

    @property
    def state(self) -> str:
        if self.adopted_pid is not None:
            return "running (adopted)" if self._adopted_alive() else "exited"
        if self.process is None:
            return "not-started"
        return "running" if self.process.poll() is None else f"exited ({self.process.returncode})"

    def stop(self, include_plant: bool = True) -> None:
        self._stopping.set()
        if self.adopted_pid is not None and self._adopted_alive():
            os.kill(self.adopted_pid, signal.SIGTERM)
            deadline = time.monotonic() + 10
            while self._adopted_alive() and time.monotonic() < deadline:
                time.sleep(0.05)
        if self.process is not None:
            terminate(self.process)
        if include_plant and self.settings.worker_clock == "realtime":
            stop_plant(self.plant_link)
