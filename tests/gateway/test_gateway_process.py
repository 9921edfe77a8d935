"""The gateway process under ``lbcb-om serve`` (virtual clock, free ports): serve starts
it, ``/api/health`` lists it and its sessions, remote control is refused until an
operator in control enables it, a remote step goes through the backend (audited with
the session and the client's address), a killed gateway is restarted, and the local
e-stop wins over the remote coordinator."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest

from backend.core.config import Settings
from fakes import LineClient

PASSWORD = "gateway-admin-password"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    last = None
    while time.monotonic() < deadline:
        try:
            last = predicate()
            if last:
                return last
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{what} never held (last: {last})")


class Serve:
    def __init__(self, data_dir: Path):
        self.data_dir = data_dir
        self.port, self.text_port, self.binary_port = _free_port(), _free_port(), _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.settings = Settings(data_dir=data_dir)
        self.process: subprocess.Popen | None = None
        self.text_clients: list[LineClient] = []

    def start(self) -> None:
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
                   LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
        log = open(self.data_dir.parent / "serve.log", "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(self.data_dir),
             "--port", str(self.port), "--clock", "virtual", "--gateway-port", str(self.text_port),
             "--openfresco-port", str(self.binary_port)],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        _wait(lambda: self.health()["status"] == "ok", what="serve healthy")

    def health(self) -> dict:
        return httpx.get(f"{self.base}/api/health", timeout=5).json()

    def client(self) -> httpx.Client:
        client = httpx.Client(base_url=self.base, timeout=30)
        token = client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
        client.headers["Authorization"] = f"Bearer {token}"
        return client

    def text_client(self) -> LineClient:
        client = LineClient(socket.create_connection(("127.0.0.1", self.text_port), timeout=60))
        self.text_clients.append(client)
        return client

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()


@pytest.fixture(scope="module")
def serve(tmp_path_factory):
    data = tmp_path_factory.mktemp("gateway") / "data"
    server = Serve(data)
    server.start()
    yield server
    server.stop()
    from control_worker.simulation.plant_process import stop
    from backend.runtime.supervisor import WorkerSupervisor

    supervisor = WorkerSupervisor(server.settings)
    pid = supervisor._running_worker()
    if pid is not None:
        os.kill(pid, signal.SIGTERM)
    stop(supervisor.plant_link)


@pytest.fixture(autouse=True)
def _text_clients_closed(request):
    """A test's text connections end with it: the next test finds no session of its."""
    yield
    if "serve" in request.fixturenames:
        server = request.getfixturevalue("serve")
        for client in server.text_clients:
            client.sock.close()
        server.text_clients.clear()


def _command(client: httpx.Client, method: str, **params):
    response = client.post(f"/api/commands/{method}", json=params)
    assert response.status_code == 200, response.text
    return response.json()["result"]


def _remote_control(serve, enabled: bool) -> httpx.Client:
    """Remote control switched ``enabled`` by the admin, who then holds control; the
    previous test's session, if any, released. Each test starts from here, so that the
    module's tests pass in any order on the one server they share."""
    client = serve.client()
    assert client.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
    switched = client.post("/api/gateway/remote-control", json={"enabled": enabled})
    assert switched.status_code == 200, switched.text
    _wait(lambda: serve.health()["gateway"]["holder"] is None, what="previous session released")
    return client


def _at_high_pressure(client: httpx.Client) -> None:
    """Any e-stop or fault a test before left reset, the box balanced at high pressure."""
    status = _command(client, "status")
    if status["phase"] in ("e-stop", "fault"):
        _command(client, "fault_reset")
    elif status["pressure"] == "high" and status["balanced"]:
        return
    if status["pressure"] != "off":
        _command(client, "pressure", state="off")
    _command(client, "auto_balance")
    _wait(lambda: _command(client, "status")["balanced"], what="balanced")
    _command(client, "pressure", state="low")
    _command(client, "pressure", state="high")


def test_serve_starts_the_gateway_and_health_lists_it(serve):
    _remote_control(serve, False)
    gateway = _wait(lambda: (lambda g: g if g["sessions"] == [] else None)(serve.health()["gateway"]),
                    what="the tests before's connections ended")
    assert gateway["state"] == "running" and gateway["pid"] > 0
    assert gateway["port"] == serve.text_port and gateway["remote_control"] is False
    assert gateway["sessions"] == [] and gateway["holder"] is None


def test_remote_control_is_refused_until_an_operator_in_control_enables_it(serve):
    client = _remote_control(serve, False)
    assert client.post("/api/control/release").status_code == 200
    text = serve.text_client()
    reply = text.ask("open-session\tearly")
    assert reply[0] == "NOK" and "not enabled" in reply[3]
    assert client.post("/api/gateway/remote-control", json={"enabled": True}).status_code == 409   # no control
    assert client.post("/api/control/claim").status_code == 200
    switched = client.post("/api/gateway/remote-control", json={"enabled": True})
    assert switched.status_code == 200 and switched.json()["remote_control"] is True
    assert text.ask("open-session\tsession-1") == ["OK", "0", "session-1", "open-session"]
    listed = _wait(lambda: [s for s in serve.health()["gateway"]["sessions"] if s["session"] == "session-1"],
                   what="session in health")
    assert listed[0]["protocol"] == "text" and listed[0]["client"].startswith("127.0.0.1:")
    assert serve.health()["gateway"]["holder"]["session"] == "session-1"
    assert serve.text_client().ask("open-session\tsecond")[0] == "NOK"       # one controller at a time
    text.ask("close-session\tbye")


def test_a_remote_step_goes_through_the_backend_and_is_audited(serve):
    client = _remote_control(serve, True)
    _at_high_pressure(client)
    text = serve.text_client()
    assert text.ask("open-session\tsession-2")[0] == "OK"
    # outside the Cartesian displacement band (±25.4 mm on the 1/5th box): refused, nothing sent
    assert text.ask("propose\tfar\tMDL-00-01\tx\tdisplacement\t5.0000000000e-02")[0] == "NOK"
    assert text.ask("execute\tfar")[0] == "NOK"
    # within the band but a larger step than the increment limit (a fifth of X's half stroke, 10.2 mm)
    reply = text.ask("propose\tjump\tMDL-00-01\tx\tdisplacement\t2.0000000000e-02")
    assert reply[0] == "NOK" and "increment" in reply[3]
    x = _command(client, "status")["target_pose"][0] + 5e-4       # where the tests before left it
    reply = text.ask(f"propose\tstep1\tMDL-00-01\tx\tdisplacement\t{x:.10e}")
    assert reply == ["OK", "0", "step1", "propose", "Accepted"]
    assert text.ask("execute\tstep1") == ["OK", "0", "step1", "execute", "Done"]
    point = text.ask("get-control-point\tcp\tMDL-00-01")
    assert point[4:6] == ["x", "displacement"]
    assert abs(float(point[6]) - x) < 0.05e-3
    events = client.get("/api/events", params={"kind": "command"}).json()
    remote = [e for e in events if e["message"].startswith("gateway ") and e["data"].get("session") == "session-2"]
    assert remote and remote[0]["data"]["client"].startswith("127.0.0.1:")
    assert remote[0]["data"]["params"]["target"][0] == float(f"{x:.10e}")
    text.ask("close-session\tbye")


def test_a_killed_gateway_is_restarted(serve):
    _remote_control(serve, True)
    before = serve.health()["gateway"]
    os.kill(before["pid"], signal.SIGKILL)
    after = _wait(lambda: (lambda g: g if g["state"] == "running" and g["pid"] != before["pid"] else None)(
        serve.health()["gateway"]), what="gateway restarted")
    assert after["restarts"] == before["restarts"] + 1
    text = _wait(serve.text_client, what="text port back")
    assert text.ask("open-session\tafter-restart")[0] == "OK"
    text.ask("close-session\tbye")


def test_a_remote_step_ended_early_is_answered_not_done(serve):
    """An operator's cancel while a remote step ramps: the worker ends the step and goes
    idle, which on its own looks like the end of a step; the execute must say NOK."""
    client = _remote_control(serve, True)
    _at_high_pressure(client)
    settings = client.get("/api/settings").json()
    slow = {**settings, "ramp_hold": {**settings["ramp_hold"], "ramp_time_s": 60.0}}
    assert client.put("/api/settings", json=slow).status_code == 200
    try:
        text = _wait(serve.text_client, what="text port")
        assert text.ask("open-session\tsession-cancel")[0] == "OK"
        x = _command(client, "status")["target_pose"][0] + 1e-3
        assert text.ask(f"propose\tslow\tMDL-00-01\tx\tdisplacement\t{x:.10e}")[0] == "OK"
        answer: list = []
        executing = threading.Thread(target=lambda: answer.append(text.ask("execute\tslow")))
        executing.start()
        _wait(lambda: _command(client, "status")["phase"] == "ramp", timeout_s=30, what="the step ramping")
        _command(client, "cancel")
        executing.join(timeout=60)
        assert answer and answer[0][:3] == ["NOK", "0", "slow"], answer
        assert _command(client, "status")["phase"] == "idle"
        text.ask("close-session\tbye")
    finally:
        assert client.put("/api/settings", json=settings).status_code == 200


def test_the_local_estop_wins(serve):
    client = _remote_control(serve, True)
    _at_high_pressure(client)
    text = _wait(serve.text_client, what="text port")
    assert text.ask("open-session\tsession-3")[0] == "OK"
    x = _command(client, "status")["target_pose"][0] + 1e-3
    assert text.ask(f"propose\tafter-estop\tMDL-00-01\tx\tdisplacement\t{x:.10e}")[0] == "OK"
    assert client.post("/api/commands/estop", json={}).status_code == 200
    _wait(lambda: _command(client, "status")["phase"] == "e-stop", what="e-stop phase")
    before = _command(client, "status")["steps"]
    reply = text.ask("execute\tafter-estop")
    assert reply[:3] == ["NOK", "0", "after-estop"]
    assert _command(client, "status")["steps"] == before
    refused = [e for e in client.get("/api/events", params={"kind": "command"}).json()
               if e["data"].get("session") == "session-3"]
    assert refused and "step refused" in refused[0]["message"] and refused[0]["data"]["refused"]
    text.ask("close-session\tbye")


def test_disabling_remote_control_ends_the_remote_sessions_control(serve):
    client = _remote_control(serve, True)
    text = _wait(serve.text_client, what="text port")
    assert text.ask("open-session\tsession-4")[0] == "OK"
    _wait(lambda: serve.health()["gateway"]["holder"], what="holder listed")
    switched = client.post("/api/gateway/remote-control", json={"enabled": False})
    assert switched.status_code == 200 and switched.json()["holder"] is None
    reply = text.ask("propose\tlate\tMDL-00-01\tx\tdisplacement\t1.0000000000e-04")
    assert reply[0] == "NOK" and "not enabled" in reply[3]
    events = client.get("/api/events", params={"kind": "remote-control"}).json()
    assert [e["data"]["enabled"] for e in events[:2]] == [False, True]


def test_the_gateway_ends_with_a_killed_backend(tmp_path):
    server = Serve(tmp_path / "data")
    server.start()
    pid = server.health()["gateway"]["pid"]
    try:
        server.process.send_signal(signal.SIGKILL)          # only the backend: its children live on
        server.process.wait()

        def gone() -> bool:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                return True
            with open(f"/proc/{pid}/stat") as stat:           # a zombie until its parent reaps it
                return stat.read().split(") ")[1].startswith("Z")
        _wait(gone, timeout_s=20, what="gateway ended")
    finally:
        from backend.runtime.supervisor import WorkerSupervisor
        from control_worker.simulation.plant_process import stop

        supervisor = WorkerSupervisor(server.settings)
        worker = supervisor._running_worker()
        if worker is not None:
            os.kill(worker, signal.SIGTERM)
        stop(supervisor.plant_link)
