"""What the real-OpenSees tests share: the one-storey frame run by openseespy in a child
process, the stiffness the binary gateway reports, and a served station with the linear
aluminium column (App. B.2) at high pressure.

OpenSees runs in a child process: its sockets block without releasing Python's lock, so it
cannot share a process with the server it talks to.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
from binary_client import BinaryClient

from backend.gateway import binary_protocol

PASSWORD = "opensees-admin-password"
DT_S = 0.01
ALPHA_OPENSEES = 0.9              # report α = −0.1 (DESIGN §10: OpenSees writes 1 + α)

#: A one-storey shear frame (mass on a spring, AlphaOS, algorithm Linear) under a ground
#: acceleration ``ground·sin(2π·(f0 + (f1 − f0)·t / 2T)·t)`` (f0 = f1: a plain sine), with
#: mass-proportional damping; its spring a genericClient on ``port`` (0: none), then an
#: elastic spring of ``stiffness``. Prints {"hybrid": [...] or null, "pure": [...]}.
MODEL = """
import json, math, sys
import openseespy.opensees as ops

port, stiffness, steps, dt, mass, alpha, ground, damping, f0, f1 = int(sys.argv[1]), float(sys.argv[2]), \\
    int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7]), \\
    float(sys.argv[8]), float(sys.argv[9]), float(sys.argv[10])

def run(spring):
    ops.wipe()
    ops.model('basic', '-ndm', 1, '-ndf', 1)
    ops.node(1, 0.0)
    ops.node(2, 0.0)
    ops.fix(1, 1)
    ops.mass(2, mass)
    spring()
    if damping:
        ops.rayleigh(damping, 0.0, 0.0, 0.0)      # mass proportional: the element adds none
    duration = steps * dt
    motion = [ground * math.sin(2 * math.pi * (f0 + (f1 - f0) * i * dt / (2 * duration)) * i * dt)
              for i in range(steps + 2)]
    ops.timeSeries('Path', 1, '-dt', dt, '-values', *motion)
    ops.pattern('UniformExcitation', 1, 1, '-accel', 1)
    ops.constraints('Plain')
    ops.numberer('Plain')
    ops.system('FullGeneral')
    ops.algorithm('Linear')
    ops.integrator('AlphaOS', alpha)
    ops.analysis('Transient')
    history = []
    for _ in range(steps):
        if ops.analyze(1, dt) != 0:
            raise SystemExit('analysis failed')
        history.append(ops.nodeDisp(2, 1))
    ops.wipe()
    return history

def remote():
    ops.element('genericClient', 1, '-node', 1, 2, '-dof', 1, '-dof', 1, '-server', port, '127.0.0.1')

def local():
    ops.uniaxialMaterial('Elastic', 1, stiffness)
    ops.element('zeroLength', 1, 1, 2, '-mat', 1, '-dir', 1)

hybrid = run(remote) if port else None
print(json.dumps({'hybrid': hybrid, 'pure': run(local)}))
"""


def run_model(port: int, stiffness_n_per_m: float, steps: int, mass_kg: float, ground_m_s2: float,
              damping_per_s: float = 0.0, sweep_hz: tuple[float, float] = (1.0, 1.0),
              timeout_s: float = 240.0) -> dict:
    """:data:`MODEL` in a child process: {"hybrid": history or None, "pure": history}, m."""
    args = [port, stiffness_n_per_m, steps, DT_S, mass_kg, ALPHA_OPENSEES, ground_m_s2, damping_per_s, *sweep_hz]
    done = subprocess.run([sys.executable, "-c", MODEL, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout_s)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[0])


def reported_stiffness(port: int) -> float:
    """k of the element's [[k, −k], [−k, k]] as the gateway reports it (getTangentStiff)."""
    client = BinaryClient(port)
    k = client.ask(binary_protocol.GET_TANGENT_STIFF)[:4].reshape(2, 2, order="F")
    client.send(binary_protocol.DIE)
    assert client.closed_by_server()
    np.testing.assert_allclose(k, k[1, 1] * np.array([[1, -1], [-1, 1]]))
    return float(k[1, 1])


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{what} never held")


@contextlib.contextmanager
def served_column(folder: Path, ramp_hold: dict, mapping: dict) -> Iterator[tuple[int, float]]:
    """``lbcb-om serve --clock virtual --remote-control`` in ``folder`` with the linear column,
    the worker's ``ramp_hold`` settings and the binary ``mapping``, balanced, pressure high:
    (binary port, the specimen's elastic stiffness K_xx, N/m). Stopped on leaving, with its
    worker and plant."""
    from control_worker.simulation.specimens import LinearBeamColumn
    from control_worker.worker.config import WorkerConfig

    data = folder / "data"
    data.mkdir(parents=True)
    stiffness = LinearBeamColumn().elastic_stiffness()
    config = WorkerConfig().model_dump(mode="json")
    config["hardware"]["specimen"] = {"kind": "linear-beam-column", "params": {}, "attached": True}
    config["ramp_hold"].update(ramp_hold)
    config["initial_stiffness"] = stiffness.tolist()
    (data / "worker-config.json").write_text(json.dumps(config))
    (folder / "map.json").write_text(json.dumps(mapping))
    port, binary_port = free_port(), free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
               LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
    with open(folder / "serve.log", "ab") as log:
        serve = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(data), "--port", str(port),
             "--clock", "virtual", "--remote-control", "--gateway-port", str(free_port()),
             "--openfresco-port", str(binary_port), "--openfresco-map", str(folder / "map.json")],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _ready(f"http://127.0.0.1:{port}", binary_port)
        yield binary_port, float(stiffness[0, 0])
    finally:
        _stop(serve, data)


def _ready(base: str, binary_port: int) -> None:
    """Wait for serve and its gateway; balance the box and bring the pressure high."""
    def healthy() -> bool:
        health = httpx.get(f"{base}/api/health", timeout=5).json()
        return health["status"] == "ok" and health["gateway"]["state"] == "running"

    wait(healthy, 90, "serve, its worker and its gateway running")
    client = httpx.Client(base_url=base, timeout=60)
    token = client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
    client.headers["Authorization"] = f"Bearer {token}"
    assert client.post("/api/control/claim").status_code == 200

    def command(method, **params):
        response = client.post(f"/api/commands/{method}", json=params)
        assert response.status_code == 200, response.text
        return response.json()["result"]

    command("auto_balance")
    wait(lambda: command("status")["balanced"], 60, "balanced")
    command("pressure", state="low")
    command("pressure", state="high")
    wait(lambda: socket.create_connection(("127.0.0.1", binary_port), timeout=1).close() is None, 30,
         "binary port open")


def _stop(serve: subprocess.Popen, data: Path) -> None:
    from backend.core.config import Settings
    from backend.runtime.supervisor import WorkerSupervisor
    from control_worker.simulation.plant_process import stop

    serve.send_signal(signal.SIGTERM)
    try:
        serve.wait(timeout=30)
    except subprocess.TimeoutExpired:
        serve.kill()
    supervisor = WorkerSupervisor(Settings(data_dir=data))
    pid = supervisor._running_worker()
    if pid is not None:
        os.kill(pid, signal.SIGTERM)
    stop(supervisor.plant_link)
