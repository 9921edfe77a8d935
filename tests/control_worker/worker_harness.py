"""Helpers for tests that run the real control worker in its own process.

:class:`WorkerProcess` starts ``python -m control_worker`` with a unique socket,
shared-memory name and plant-link name, and cleans up everything it may have
left behind (the worker, the detached plant process, ``/dev/shm`` segments, the
socket file). :class:`Heartbeat` plays the backend's heartbeat on its own
connection; :class:`EventLog` keeps every pushed event of a client (the
client's ``wait_for`` throws away the events it skips); :class:`PlantProbe`
reads the plant link directly, as a second observer of the box that does not
depend on the worker being alive, and :class:`PlantFaults` injects faults into
the simulated box through the same link.
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from control_worker.hardware import plant_link
from control_worker.processes import pid_alive
from control_worker.worker.client import WorkerClient, WorkerError

REPO = Path(__file__).resolve().parents[2]


def virtual_worker(tmp_path: Path, config=None, ready: bool = True):
    """A :class:`Worker` in this process on the virtual clock (no watchdog by
    default); ``ready``: auto-balanced with pressure high. Close it after use."""
    from control_worker.worker.config import WorkerConfig
    from control_worker.worker.service import Worker

    tag = uuid.uuid4().hex[:8]
    worker = Worker(config or WorkerConfig(heartbeat_timeout_s=0), str(tmp_path / "w.sock"),
                    f"lbcb-test-{tag}", tmp_path / "journal", clock="virtual")
    if ready:
        worker.runner.auto_balance()
        worker.runner.set_pressure("low")
        worker.runner.set_pressure("high")
    return worker


def run_ticks(worker, n: int) -> None:
    """``n`` ticks of an in-process worker on its virtual clock."""
    for _ in range(n):
        worker._tick(worker.clock.wait()[0])
SHM_DIR = Path("/dev/shm")
ACTUATORS = ("X1", "X2", "Y1", "Z1", "Z2", "Z3")


def wait_until(predicate, timeout_s: float, interval_s: float = 0.02, message: str = "condition"):
    """Poll ``predicate`` until it returns something truthy; that value, or AssertionError."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {message}")
        time.sleep(interval_s)


# ---- the plant link, read directly ---------------------------------------------------------
class PlantProbe:
    """Read-only view of a plant link: readings, held command, heartbeat, pid."""

    def __init__(self, link: str):
        self._shm, self.values = plant_link.attach(link)

    @property
    def pid(self) -> int:
        return int(self.values[2])

    @property
    def heartbeat(self) -> int:
        return int(self.values[3])

    def reading(self) -> np.ndarray:
        """[strokes 6, forces 6, servo errors 6, pressure code, plant time] (seqlocked)."""
        out = plant_link.read_consistent(self.values, 24, slice(25, 45), budget_s=0.5)
        assert out is not None, "no consistent plant reading in 0.5 s"
        return out

    def strokes(self) -> np.ndarray:
        return self.reading()[0:6]

    def pressure_code(self) -> int:
        return int(self.reading()[18])

    def command(self) -> np.ndarray:
        """The actuator command the plant holds (what the worker wrote last)."""
        out = plant_link.read_consistent(self.values, 8, slice(9, 15), budget_s=0.5)
        assert out is not None, "no consistent plant command in 0.5 s"
        return out

    def sample(self, duration_s: float, interval_s: float = 0.002) -> dict[str, np.ndarray]:
        """Readings for ``duration_s``: strokes (n, 6), commands (n, 6), plant time (n,)."""
        strokes, commands, times = [], [], []
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            r = self.reading()
            strokes.append(r[0:6])
            times.append(r[19])
            commands.append(self.command())
            time.sleep(interval_s)
        return {"strokes": np.array(strokes), "commands": np.array(commands), "time": np.array(times)}

    def close(self) -> None:
        self.values = None
        self._shm.close()


class PlantFaults:
    """Inject faults into the plant process through its link (fields 48-50)."""

    def __init__(self, link: str):
        self._shm, self.values = plant_link.attach(link)

    def sensor(self, kind: str, channel: int) -> None:
        """``kind`` "nan", "inf", "frozen" or "none" on channel 0-5 (LVDTs) or 6-11 (load cells)."""
        self.values[plant_link.FAULT_CHANNEL] = channel
        self.values[plant_link.FAULT_SENSOR] = plant_link.SENSOR_FAULTS[kind]

    def stall(self, actuator: int | None) -> None:
        """Stop actuator 0-5 where it is; None frees it."""
        self.values[plant_link.FAULT_STALL] = 0 if actuator is None else actuator + 1

    def clear(self) -> None:
        self.sensor("none", 0)
        self.stall(None)

    def close(self) -> None:
        self.values = None
        self._shm.close()


# ---- events ------------------------------------------------------------------------------
class EventLog:
    """Every event pushed to ``client``, in arrival order; nothing is discarded."""

    def __init__(self, client: WorkerClient):
        self.client = client
        self.seen: list[dict] = []
        self._taken: set[int] = set()

    def pump(self, timeout_s: float = 0.0) -> None:
        try:
            message = self.client.events.get(timeout=timeout_s) if timeout_s > 0 \
                else self.client.events.get_nowait()
        except queue.Empty:
            return
        self.seen.append(message)
        while True:
            try:
                self.seen.append(self.client.events.get_nowait())
            except queue.Empty:
                return

    def named(self, name: str) -> list[dict]:
        """Data of every event ``name`` received so far."""
        self.pump()
        return [m["data"] for m in self.seen if m["event"] == name]

    def wait(self, name: str, timeout_s: float = 30.0, predicate=None) -> dict:
        """The oldest not yet taken event ``name`` (satisfying ``predicate``): its data."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.pump()
            for i, message in enumerate(self.seen):
                if i in self._taken or message["event"] != name:
                    continue
                if predicate is None or predicate(message["data"]):
                    self._taken.add(i)
                    return message["data"]
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                names = [m["event"] for m in self.seen]
                raise AssertionError(f"no {name!r} event within {timeout_s} s; events so far: {names}")
            self.pump(min(remaining, 0.1))


# ---- heartbeats ------------------------------------------------------------------------------
class Heartbeat:
    """Send ``heartbeat`` every ``period_s`` on a connection of its own.

    ``pause()`` / ``resume()`` stop and restart the beats; ``stop()`` ends the
    thread and closes the connection. A lost worker ends the thread quietly.
    """

    def __init__(self, socket_path: str, period_s: float = 0.2):
        self.period_s = period_s
        self.client = WorkerClient(socket_path, connect_timeout_s=20.0)
        self.beats = 0
        self.last_sent = 0.0            # time.monotonic() when the last answered heartbeat went out
        self.errors: list[str] = []
        self._beating = threading.Event()
        self._beating.set()
        self._stop = threading.Event()
        self._idle = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="test-heartbeat")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self._beating.is_set():
                self._idle.clear()
                try:
                    sent = time.monotonic()
                    self.client.call("heartbeat", timeout_s=5.0)
                    self.last_sent = sent
                    self.beats += 1
                except (OSError, TimeoutError, WorkerError) as exc:
                    self.errors.append(repr(exc))
                    if not self.client.connected:
                        break
            else:
                self._idle.set()
            self._stop.wait(self.period_s)
        self._idle.set()

    def wait_beats(self, n: int = 1, timeout_s: float = 10.0) -> None:
        target = self.beats + n
        wait_until(lambda: self.beats >= target, timeout_s, message=f"{n} heartbeat(s) answered")

    def pause(self) -> None:
        """Stop beating; returns once no heartbeat is in flight."""
        self._beating.clear()
        self._idle.clear()
        assert self._idle.wait(10.0), "heartbeat thread did not pause"

    def resume(self) -> None:
        self._beating.set()

    def stop(self) -> None:
        self._stop.set()
        self._beating.set()
        self._thread.join(timeout=10.0)
        self.client.close()


# ---- the worker process ------------------------------------------------------------------------
class WorkerProcess:
    """One control worker run as ``python -m control_worker`` (restartable).

    Parameters
    ----------
    tmp_path : Path
        For the journal, the configuration file and the logs.
    config : dict, optional
        Written to a worker configuration JSON file (``--config``).
    clock, plant : str
        ``--clock`` and ``--plant``.
    """

    def __init__(self, tmp_path: Path, config: dict | None = None, clock: str = "realtime",
                 plant: str = "process", rate_hz: float = 1000.0):
        uid = uuid.uuid4().hex[:12]
        self.tmp_path = Path(tmp_path)
        self.socket = f"/tmp/lbw-{uid}.sock"            # Unix socket paths must stay < 108 bytes
        self.shm = f"lbcbtest-{uid}"
        self.link = f"lbcbtest-{uid}-plant"
        self.journal = self.tmp_path / "journal"
        self.clock, self.plant, self.rate_hz = clock, plant, rate_hz
        self.config_path: Path | None = None
        if config is not None:
            self.config_path = self.tmp_path / "worker.json"
            self.config_path.write_text(json.dumps(config))
        self.process: subprocess.Popen | None = None
        self.plant_pids: set[int] = set()
        self.clients: list[WorkerClient] = []
        self.heartbeats: list[Heartbeat] = []
        self.starts = 0

    # -- lifecycle --
    def command_line(self) -> list[str]:
        command = [sys.executable, "-m", "control_worker", "--socket", self.socket, "--shm", self.shm,
                   "--journal", str(self.journal), "--clock", self.clock, "--plant", self.plant,
                   "--plant-link", self.link, "--rate", str(self.rate_hz)]
        if self.config_path is not None:
            command += ["--config", str(self.config_path)]
        return command

    @property
    def log_path(self) -> Path:
        return self.tmp_path / f"worker-{self.starts}.log"

    def log_text(self) -> str:
        texts = []
        for k in range(1, self.starts + 1):
            path = self.tmp_path / f"worker-{k}.log"
            if path.exists():
                texts.append(f"--- worker run {k} ---\n" + path.read_text(errors="replace")[-4000:])
        return "\n".join(texts)

    def spawn(self) -> subprocess.Popen:
        """Start the worker process (output to this run's log); do not wait for it."""
        assert self.process is None or self.process.poll() is not None, "worker already running"
        self.starts += 1
        env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        with open(self.log_path, "wb") as log:
            self.process = subprocess.Popen(self.command_line(), cwd=REPO, env=env, stdin=subprocess.DEVNULL,
                                            stdout=log, stderr=subprocess.STDOUT)
        return self.process

    def start(self, timeout_s: float = 30.0) -> None:
        """Start the worker and wait until its socket accepts connections."""
        self.spawn()
        started = time.monotonic()
        while True:
            if self.process.poll() is not None:
                raise AssertionError(f"worker exited with status {self.process.returncode} at start:\n"
                                     f"{self.log_text()}")
            if os.path.exists(self.socket) and self._can_connect():
                break
            if time.monotonic() - started > timeout_s:
                raise AssertionError(f"worker socket not ready after {timeout_s} s:\n{self.log_text()}")
            time.sleep(0.05)
        self._note_plant()

    def _can_connect(self) -> bool:
        import socket

        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(self.socket)
            return True
        except OSError:
            return False
        finally:
            probe.close()

    def _note_plant(self) -> None:
        if self.plant != "process":
            return
        try:
            probe = PlantProbe(self.link)
        except plant_link.PlantLinkError:
            return
        try:
            if probe.pid > 0:
                self.plant_pids.add(probe.pid)
        finally:
            probe.close()

    def connect(self) -> WorkerClient:
        client = WorkerClient(self.socket, connect_timeout_s=20.0)
        self.clients.append(client)
        return client

    def heartbeat(self, period_s: float = 0.2) -> Heartbeat:
        beat = Heartbeat(self.socket, period_s)
        self.heartbeats.append(beat)
        return beat

    @property
    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    @property
    def pid(self) -> int:
        assert self.process is not None
        return self.process.pid

    def wait_exit(self, timeout_s: float = 20.0) -> int:
        assert self.process is not None
        try:
            return self.process.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"worker did not exit within {timeout_s} s:\n{self.log_text()}") from None

    def kill(self, sig: int = signal.SIGKILL) -> int:
        """Signal the worker and reap it; its exit status."""
        self.process.send_signal(sig)
        return self.wait_exit()

    def drop_connections(self) -> None:
        for beat in self.heartbeats:
            beat.stop()
        self.heartbeats.clear()
        for client in self.clients:
            client.close()
        self.clients.clear()

    def restart_plant(self) -> int:
        """Start a new plant process behind the link (after one died); its pid."""
        from control_worker.simulation.plant_process import spawn

        pid = spawn(self.link, str(self.config_path) if self.config_path else None, self.rate_hz)
        self.plant_pids.add(pid)
        return pid

    def limit_file_size(self, max_bytes: int | None) -> None:
        """Set the worker's RLIMIT_FSIZE (None: unlimited): a write beyond it fails
        with EFBIG, as on a full disk (CPython ignores SIGXFSZ)."""
        limit = resource.RLIM_INFINITY if max_bytes is None else max_bytes
        hard = resource.prlimit(self.pid, resource.RLIMIT_FSIZE)[1]
        resource.prlimit(self.pid, resource.RLIMIT_FSIZE, (limit, hard))

    def stop_plant(self, timeout_s: float = 10.0) -> None:
        """SIGTERM every plant this worker used; wait until each is gone."""
        self._note_plant()
        for pid in sorted(self.plant_pids):
            if pid_alive(pid):
                os.kill(pid, signal.SIGTERM)
        for pid in sorted(self.plant_pids):
            wait_until(lambda pid=pid: not pid_alive(pid), timeout_s, message=f"plant pid {pid} to exit")

    def segments(self) -> set[str]:
        """Which of this test's segments exist in /dev/shm."""
        return {name for name in (self.shm, self.link) if (SHM_DIR / name).exists()}

    def cleanup(self) -> None:
        """Kill whatever is left (worker, plant), unlink leftovers. Never raises."""
        with contextlib.suppress(Exception):
            self.drop_connections()
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        self._note_plant()
        for pid in sorted(self.plant_pids):
            for sig in (signal.SIGTERM, signal.SIGKILL):
                if not pid_alive(pid):
                    break
                try:
                    os.kill(pid, sig)
                except ProcessLookupError:
                    break
                deadline = time.monotonic() + 5.0
                while pid_alive(pid) and time.monotonic() < deadline:
                    time.sleep(0.02)
        for name in (self.shm, self.link):
            try:
                (SHM_DIR / name).unlink()
            except FileNotFoundError:
                pass
        try:
            os.unlink(self.socket)
        except FileNotFoundError:
            pass


# ---- common sequences ----------------------------------------------------------------------------
def status(client: WorkerClient) -> dict:
    return client.call("status", timeout_s=10.0)


def wait_status(client: WorkerClient, predicate, timeout_s: float = 30.0, message: str = "status") -> dict:
    """Poll ``status`` until ``predicate(status)``; that status."""
    last: dict = {}

    def check():
        nonlocal last
        last = status(client)
        return last if predicate(last) else None

    try:
        return wait_until(check, timeout_s, interval_s=0.05, message=message)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; last status: {last}") from None


def safe_start(client: WorkerClient, timeout_s: float = 40.0) -> dict:
    """Auto-balance with pressure off, then pressure low, then high (§5.4.1)."""
    client.call("auto_balance")
    wait_status(client, lambda s: s["phase"] != "balancing" and s["balanced"], timeout_s,
                "auto-balance to finish")
    assert client.call("pressure", state="low") == {"pressure": "low"}
    assert client.call("pressure", state="high") == {"pressure": "high"}
    return status(client)


def shutdown(worker: WorkerProcess, client: WorkerClient) -> int:
    """Ask the worker to stop; its exit status. The reply must arrive: the
    worker flushes what is queued for its clients before it hangs up."""
    assert client.call("shutdown") == {"stopping": True}
    status = worker.wait_exit()
    worker.drop_connections()
    return status


def refused(client: WorkerClient, method: str, **params) -> WorkerError:
    """Call ``method`` expecting a refusal; the WorkerError."""
    try:
        result = client.call(method, **params)
    except WorkerError as exc:
        return exc
    raise AssertionError(f"{method} {params} was accepted: {result}")


@functools.cache
def _kinematics():
    from control_worker.geometry import preset
    from control_worker.kinematics import Kinematics

    return Kinematics(preset("fifth-scale-left"))


def pose_of(strokes) -> np.ndarray:
    """Pose of the nominal default box (fifth-scale-left) from six strokes."""
    return np.array(_kinematics().forward(list(map(float, strokes))))
