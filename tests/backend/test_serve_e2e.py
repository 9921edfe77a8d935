"""End to end through ``lbcb-om serve``: a real sequence, and a backend killed mid-run.

The server runs as its own process (with its worker and plant processes) on a
free loopback port; the tests talk HTTP to it like a lab user's scripts would.
"""

from __future__ import annotations

import csv
import io
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from backend.core.config import Settings

PASSWORD = "e2e-admin-password"
SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``lbcb-om serve`` on the real-time clock (as a lab runs it) or, with ``clock="virtual"``,
    on the virtual one."""

    def __init__(self, data_dir: Path, clock: str = "realtime"):
        self.data_dir = data_dir
        self.clock = clock
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen | None = None
        self.settings = Settings(data_dir=data_dir)

    def start(self) -> None:
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,        # "ok" whatever the disk's free space
                   LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
        log = open(self.data_dir.parent / f"serve-{self.port}.log", "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(self.data_dir),
             "--port", str(self.port), "--clock", self.clock], env=env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
        self.wait(lambda h: h["status"] == "ok", timeout_s=60)

    def health(self) -> dict:
        return httpx.get(f"{self.base}/api/health", timeout=5).json()

    def wait(self, predicate, timeout_s: float = 30.0):
        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            try:
                last = self.health()
                if predicate(last):
                    return last
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise TimeoutError(f"server not ready: {last}")

    def client(self) -> httpx.Client:
        client = httpx.Client(base_url=self.base, timeout=15)
        token = client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
        client.headers["Authorization"] = f"Bearer {token}"
        return client

    def kill9(self) -> None:
        self.process.send_signal(signal.SIGKILL)      # only the server: its worker lives on
        self.process.wait()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()


@pytest.fixture
def server(tmp_path, request):
    srv = Server(tmp_path / "data", getattr(request, "param", "realtime"))
    yield srv
    srv.stop()
    _kill_leftovers(srv.settings)


def _kill_leftovers(settings: Settings) -> None:
    """Stop a worker or plant the test left behind (e.g. after the kill -9)."""
    from backend.runtime.supervisor import WorkerSupervisor

    supervisor = WorkerSupervisor(settings)
    pid = supervisor._running_worker()
    if pid is not None:
        from control_worker.processes import pid_alive

        os.kill(pid, signal.SIGTERM)
        deadline = time.monotonic() + 10.0
        while pid_alive(pid) and time.monotonic() < deadline:     # its segments go as it exits
            time.sleep(0.05)
    from control_worker.simulation.plant_process import stop

    stop(supervisor.plant_link)
    leftovers = [n for n in os.listdir("/dev/shm") if n.startswith(settings.shm_name)]
    assert not leftovers, f"segments left behind: {leftovers}"


def _command(client: httpx.Client, method: str, **params):
    response = client.post(f"/api/commands/{method}", json=params)
    assert response.status_code == 200, response.text
    return response.json()["result"]


def _wait_status(client: httpx.Client, predicate, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = _command(client, "status")
        if predicate(status):
            return status
        time.sleep(0.1)
    raise TimeoutError(f"worker status never matched: {status}")


def _stored_steps(client: httpx.Client, run_id: int) -> int:
    return client.get(f"/api/runs/{run_id}/steps", params={"limit": 1}).json()["total"]


def _prepare(client: httpx.Client) -> int:
    assert client.post("/api/control/claim").status_code == 200
    run = client.post("/api/runs", json={"specimen_notes": "e2e", "specimen_name": "RC pier"})
    assert run.status_code == 201, run.text
    _command(client, "auto_balance")
    _wait_status(client, lambda s: s["balanced"])
    _command(client, "pressure", state="low")
    _command(client, "pressure", state="high")
    return run.json()["id"]


# The virtual clock: nothing here needs wall-clock time (the killed backend below runs on
# the real-time clock, as a lab's does).
@pytest.mark.parametrize("server", ["virtual"], indirect=True)
def test_a_real_sequence_through_serve(server):
    server.start()
    client = server.client()
    run_id = _prepare(client)
    # mixed mode's first K, measured on the pier (short ramps)
    _command(client, "measure_stiffness", ramp={"ramp_time_s": 0.2, "hold_time_s": 0.1, "tolerance_m": [3e-6] * 6})
    _wait_status(client, lambda s: s["phase"] == "idle" and s["initial_stiffness"] == "measured", timeout_s=90)
    targets = [(0.5e-3, 1500.0), (1.0e-3, 1500.0), (0.0, 1500.0)]     # x in m, Fz in N (load control)
    for x, fz in targets:
        _command(client, "step", target=[x, 0, fz, 0, 0, 0], load_axes=["z"], settings=SHORT)
        _wait_status(client, lambda s: s["phase"] == "idle")
    deadline = time.monotonic() + 20
    while _stored_steps(client, run_id) < 1 + len(targets) and time.monotonic() < deadline:
        time.sleep(0.2)
    probe = client.get(f"/api/runs/{run_id}/steps", params={"limit": 1}).json()["items"][0]
    assert probe["kind"] == "stiffness-probe"               # the measured K, stored with the run
    exported = client.get(f"/api/runs/{run_id}/export.csv")
    assert exported.status_code == 200
    probe_row, *rows = list(csv.DictReader(io.StringIO(exported.text)))
    assert len(rows) == len(targets)                       # exactly those steps after the probe
    tolerance = 50.0                                       # the default mixed-mode Fz tolerance
    for row, (x, fz) in zip(rows, targets, strict=True):
        assert float(row["Command Dx [m]"]) == pytest.approx(x, abs=1e-12)
        assert abs(float(row["Dx [m]"]) - x) < 0.05e-3
        assert abs(float(row["Fz [N]"]) - fz) <= tolerance
    stop = client.post("/api/runs/stop", json={"exit_status": "success"})
    assert stop.status_code == 200 and stop.json()["exit_status"] == "success"


def test_backend_killed_mid_run_loses_no_step(server):
    server.start()
    client = server.client()
    run_id = _prepare(client)
    targets = [{"target": [x, 0, 0, 0, 0, 0]} for x in (0.2e-3, 0.4e-3, 0.6e-3, 0.8e-3, 1.0e-3, 1.2e-3)]
    _command(client, "playlist", targets=targets)
    # Kill the backend while the playlist runs, after at least one step is stored.
    deadline = time.monotonic() + 60
    while _stored_steps(client, run_id) < 1 and time.monotonic() < deadline:
        time.sleep(0.1)
    server.kill9()
    time.sleep(1.5)          # the worker goes on, then holds when the heartbeats stop
    server.start()           # adopts the worker still running; unacknowledged steps come again
    client = server.client()
    status = _command(client, "status")
    completed = status["journal"]["last_seq"]
    deadline = time.monotonic() + 30
    while _stored_steps(client, run_id) < completed and time.monotonic() < deadline:
        time.sleep(0.2)
    page = client.get(f"/api/runs/{run_id}/steps", params={"limit": 100}).json()
    seqs = [item["journal_seq"] for item in page["items"]]
    assert seqs == list(range(1, completed + 1))          # none lost, none twice
    assert completed >= 1
    run = client.get(f"/api/runs/{run_id}").json()
    assert run["exit_status"] is None                      # the run went on with the adopted worker
    assert server.health()["worker"]["process"] == "running (adopted)"
