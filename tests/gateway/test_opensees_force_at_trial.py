"""OpenSees ``genericClient`` takes the force it is answered as the force at its trial
displacement: what the gateway's ``force`` choice does to a real hybrid run.

An undamped one-storey frame (``AlphaOS``, ``algorithm Linear``) whose spring is
the simulated box's welded aluminium column (App. B.2), driven in x through
``lbcb-om serve``'s binary gateway on a virtual clock, under a ground-motion
sweep through its 2 Hz resonance that takes the column to ~1.3 mm. The box
lands within its servo tolerance (20 µm in x, the default) of each trial, not on
it. The reference is the same OpenSees model with an elastic spring of the K the
gateway reports (getTangentStiff before any step: the box's Jacobian).

- ``force: corrected`` (the mapping's default): the force at the trial, Eq. 2.11
  with the box's Jacobian. The history must stay within ``CORRECTED_NRMS`` of the
  reference.
- ``force: measured``: the load cell's force at wherever the box landed; the
  error feeds back into the integration, undamped, and grows (asserted above
  ``MEASURED_NRMS_AT_LEAST``: the correction is what the first figure owes).

nRMS = RMS(hybrid − reference) / RMS(reference), over the whole history.
The figures are in docs/gateway.md. OpenSees runs in a child process
(``test_opensees_generic_client._run_model``'s reason).
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

STEPS = 200
DT_S = 0.01
PERIOD_S = 0.5
ALPHA_OPENSEES = 0.9              # report α = −0.1 (OpenSees writes 1 + α)
#: The sweep's ground acceleration and its frequencies (through the frame's 2 Hz), m/s², Hz.
SWEEP_M_S2 = 0.027
SWEEP_HZ = (1.0, 3.0)
PEAK_M = (1.0e-3, 1.6e-3)         # ~1.3 mm: the column elastic, the box's bands far off
CORRECTED_NRMS = 0.02
MEASURED_NRMS_AT_LEAST = 0.05
#: Short virtual ramps and holds (the step's time is not what this test is about); the stroke
#: tolerances are the defaults, 20 µm in x: the error the correction is for.
RAMP_HOLD = {"ramp_time_s": 0.1, "hold_time_s": 0.05}
PASSWORD = "opensees-admin-password"

MODEL = """
import json, math, sys
import openseespy.opensees as ops

port, stiffness, steps, dt, mass, alpha, ground, f0, f1 = int(sys.argv[1]), float(sys.argv[2]), \\
    int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7]), \\
    float(sys.argv[8]), float(sys.argv[9])

def run(spring):
    ops.wipe()
    ops.model('basic', '-ndm', 1, '-ndf', 1)
    ops.node(1, 0.0)
    ops.node(2, 0.0)
    ops.fix(1, 1)
    ops.mass(2, mass)
    spring()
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

print(json.dumps({'hybrid': run(remote), 'pure': run(local)}))
"""


@pytest.fixture(scope="module")
def opensees():
    pytest.importorskip("openseespy.opensees", reason="openseespy does not import (pip install openseespy; "
                                                      "Debian needs libblas3)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{what} never held")


def _served_column(folder, force: str):
    """Start ``lbcb-om serve --clock virtual --remote-control`` with the linear column, its mapping's
    ``force`` as given, pressure high; (process, binary port, data folder)."""
    from control_worker.simulation.specimens import LinearBeamColumn
    from control_worker.worker.config import WorkerConfig

    data = folder / "data"
    data.mkdir(parents=True)
    config = WorkerConfig().model_dump(mode="json")
    config["hardware"]["specimen"] = {"kind": "linear-beam-column", "params": {}, "attached": True}
    config["ramp_hold"].update(RAMP_HOLD)
    config["initial_stiffness"] = LinearBeamColumn().elastic_stiffness().tolist()
    (data / "worker-config.json").write_text(json.dumps(config))
    (folder / "map.json").write_text(json.dumps({"element_dofs": 2, "transform": {"x": [-1, 1]}, "force": force}))
    port, binary_port = _free_port(), _free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
               LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
    with open(folder / "serve.log", "ab") as log:
        serve = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(data), "--port", str(port),
             "--clock", "virtual", "--remote-control", "--gateway-port", str(_free_port()),
             "--openfresco-port", str(binary_port), "--openfresco-map", str(folder / "map.json")],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        _ready(f"http://127.0.0.1:{port}", binary_port)
    except BaseException:
        _stop(serve, data)
        raise
    return serve, binary_port, data


def _ready(base: str, binary_port: int) -> None:
    """Wait for serve and its gateway; balance the box and bring the pressure high."""
    def healthy() -> bool:
        health = httpx.get(f"{base}/api/health", timeout=5).json()
        return health["status"] == "ok" and health["gateway"]["state"] == "running"

    _wait(healthy, 90, "serve, its worker and its gateway running")
    client = httpx.Client(base_url=base, timeout=60)
    token = client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
    client.headers["Authorization"] = f"Bearer {token}"
    assert client.post("/api/control/claim").status_code == 200

    def command(method, **params):
        response = client.post(f"/api/commands/{method}", json=params)
        assert response.status_code == 200, response.text
        return response.json()["result"]

    command("auto_balance")
    _wait(lambda: command("status")["balanced"], 60, "balanced")
    command("pressure", state="low")
    command("pressure", state="high")
    _wait(lambda: socket.create_connection(("127.0.0.1", binary_port), timeout=1).close() is None, 30,
          "binary port open")


def _stop(serve: subprocess.Popen, data) -> None:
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


def _reported_stiffness(port: int) -> float:
    """k of the element's [[k, −k], [−k, k]] as the gateway reports it (getTangentStiff)."""
    from binary_client import BinaryClient

    from backend.gateway import binary_protocol

    client = BinaryClient(port)
    k = client.ask(binary_protocol.GET_TANGENT_STIFF)[:4].reshape(2, 2, order="F")
    client.send(binary_protocol.DIE)
    assert client.closed_by_server()
    return float(k[1, 1])


def _sweep(folder, force: str) -> dict:
    """One hybrid sweep through a fresh serve with the mapping's ``force``: its figures."""
    serve, port, data = _served_column(folder, force)
    try:
        stiffness = _reported_stiffness(port)
        mass = stiffness * (PERIOD_S / (2 * math.pi)) ** 2
        args = [port, stiffness, STEPS, DT_S, mass, ALPHA_OPENSEES, SWEEP_M_S2, *SWEEP_HZ]
        done = subprocess.run([sys.executable, "-c", MODEL, *map(str, args)], capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
    finally:
        _stop(serve, data)
    histories = json.loads(done.stdout.splitlines()[0])
    hybrid, pure = np.array(histories["hybrid"]), np.array(histories["pure"])
    return {"peak_m": float(np.max(np.abs(pure))),
            "nrms": float(np.sqrt(np.mean((hybrid - pure) ** 2)) / np.sqrt(np.mean(pure ** 2))),
            "largest_m": float(np.max(np.abs(hybrid - pure)))}


def test_generic_client_with_the_force_at_the_trial_follows_the_elastic_spring(opensees, tmp_path):
    # Two stations side by side (each its own serve, worker, plant and OpenSees): half the wall time.
    with ThreadPoolExecutor(max_workers=2) as pool:
        runs = {force: pool.submit(_sweep, tmp_path / force, force) for force in ("corrected", "measured")}
        corrected, measured = runs["corrected"].result(), runs["measured"].result()
    for name, run in (("corrected", corrected), ("measured", measured)):
        print(f"\n{name}: peak {run['peak_m'] * 1e3:.3f} mm, nRMS {run['nrms'] * 100:.2f} %, "
              f"largest difference {run['largest_m'] * 1e6:.1f} µm")
    assert PEAK_M[0] < corrected["peak_m"] < PEAK_M[1]
    assert corrected["nrms"] < CORRECTED_NRMS
    assert measured["nrms"] > MEASURED_NRMS_AT_LEAST
