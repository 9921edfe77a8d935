"""A real OpenSees (openseespy) hybrid simulation through the binary gateway.

A one-storey shear frame (mass m on a spring, a 1 Hz, 0.3 m/s² sine ground
motion) integrated with ``AlphaOS`` and ``algorithm Linear``: its spring is a
``genericClient`` element whose force comes from the box through the gateway.
Its displacement history must match the same model run purely in OpenSees with
the stiffness the gateway reported, within the control error, and each step must
be genericClient's exact sequence (DESIGN §10).

First against the linear-spring box in this process (exact), then through the
real path: ``lbcb-om serve`` on a virtual clock, its gateway process, the
backend and the worker with the simulated box and the linear aluminium column
(App. B.2), 5 % mass-proportional damping, within the displacement that the
control error's force error k·e can leave (``HISTORY_TOLERANCE_M``).

OpenSees runs in a child process: its sockets block without releasing Python's
lock, so it cannot share a process with the server it talks to.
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

import httpx
import numpy as np
import pytest
from binary_client import BinaryClient, wait_until
from fakes import FakeRemoteBox

from backend.gateway import binary_protocol
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping

STEPS = 300
DT_S = 0.01
MASS_KG = 6333.0                  # with 1 kN/mm: a 0.5 s period
ALPHA_OPENSEES = 0.9              # report α = −0.1 (DESIGN §10: OpenSees writes 1 + α)
#: The linear-spring box lands on its target exactly: only rounding is left.
EXACT_M = 1e-9
STEP_SEQUENCE = [3, 13, 14, 10, 14, 13, 3, 5]

MODEL = """
import json, math, sys
import openseespy.opensees as ops

port, stiffness, steps, dt, mass, alpha, ground, damping = int(sys.argv[1]), float(sys.argv[2]), \\
    int(sys.argv[3]), float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6]), float(sys.argv[7]), \\
    float(sys.argv[8])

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
    motion = [ground * math.sin(2 * math.pi * i * dt) for i in range(steps + 2)]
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


@pytest.fixture(scope="module")
def opensees():
    pytest.importorskip("openseespy.opensees", reason="openseespy does not import (pip install openseespy; "
                                                      "Debian needs libblas3)")


def _run_model(port: int, stiffness_n_per_m: float, steps: int = STEPS, mass_kg: float = MASS_KG,
               ground_m_s2: float = 0.3, damping_per_s: float = 0.0, timeout_s: float = 240.0) -> dict:
    args = [port, stiffness_n_per_m, steps, DT_S, mass_kg, ALPHA_OPENSEES, ground_m_s2, damping_per_s]
    done = subprocess.run([sys.executable, "-c", MODEL, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout_s)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[0])


def _reported_stiffness(port: int) -> float:
    """k of the element's [[k, −k], [−k, k]] as the gateway reports it (getTangentStiff)."""
    client = BinaryClient(port)
    k = client.ask(binary_protocol.GET_TANGENT_STIFF)[:4].reshape(2, 2, order="F")
    client.send(binary_protocol.DIE)
    assert client.closed_by_server()
    np.testing.assert_allclose(k, k[1, 1] * np.array([[1, -1], [-1, 1]]))
    return float(k[1, 1])


def test_alpha_os_through_the_gateway_matches_pure_opensees(opensees, monkeypatch):
    actions: list[int] = []
    handle = binary_protocol.BinarySession.handle

    def recording(self, message):
        actions.append(int(np.frombuffer(message[:8], dtype="<f8")[0]))
        return handle(self, message)

    monkeypatch.setattr(binary_protocol.BinarySession, "handle", recording)
    box = FakeRemoteBox()
    server = BinaryServer(box, default_mapping(), port=0)
    server.start()
    try:
        stiffness = _reported_stiffness(server.port)
        actions.clear()
        histories = _run_model(server.port, stiffness)
        assert wait_until(lambda: not server.sessions())
    finally:
        server.stop()
    hybrid, pure = np.array(histories["hybrid"]), np.array(histories["pure"])
    assert len(hybrid) == STEPS and np.max(np.abs(pure)) > 0.002          # a few mm: the test means something
    np.testing.assert_allclose(hybrid, pure, rtol=0, atol=EXACT_M)
    assert len(box.steps) >= STEPS - 1            # one per step (the box sees Alpha-OS's predictor x̃, Eq. 2.9);
    #                                               a first trial at zero does not move it
    assert actions[:2] == [3, 15] and actions[-1] == 99                   # getMass once; DIE on wipe
    body = actions[2:-1]
    assert body == STEP_SEQUENCE * STEPS
    assert box.holds == []


# -- through lbcb-om serve: gateway process, backend, worker, simulated box -------------
REAL_STEPS = 200
PERIOD_S = 0.5
DAMPING_RATIO = 0.05
GROUND_M_S2 = 0.1                 # ~1 mm, ~3 kN on the 3 kN/mm column: inside the box's bands
PASSWORD = "opensees-admin-password"
#: Short virtual ramps and holds (the step's time is not what this test is about), stroke
#: tolerances of 4 µm (the default 10-20 µm ones leave ~0.1 mm of the 1 mm here).
STROKE_TOLERANCE_M = 4e-6
RAMP_HOLD = {"ramp_time_s": 0.1, "hold_time_s": 0.05, "tolerance_m": [STROKE_TOLERANCE_M] * 6}
#: The control error at the control point: the stroke tolerance, twice over for the sensors'
#: noise and the strokes-to-Cartesian map.
CONTROL_ERROR_M = 2 * STROKE_TOLERANCE_M
#: Largest displacement a force error of k·e (|e| ≤ CONTROL_ERROR_M) can leave in a damped SDOF:
#: k·∫|h(t)|dt·e ≈ 2/(π·ζ)·e.
HISTORY_TOLERANCE_M = 2 / (math.pi * DAMPING_RATIO) * CONTROL_ERROR_M
OPENFRESCO_MAP = {"element_dofs": 2, "transform": {"x": [-1, 1]}}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if predicate():
                return
        except (httpx.HTTPError, OSError):
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{what} never held")


@pytest.fixture
def served_column(opensees, tmp_path):
    """``lbcb-om serve --clock virtual --remote-control`` with the linear column, pressure high:
    (binary port, its specimen's elastic stiffness K_xx, N/m)."""
    from backend.core.config import Settings
    from backend.runtime.supervisor import WorkerSupervisor
    from control_worker.simulation.plant_process import stop
    from control_worker.simulation.specimens import LinearBeamColumn
    from control_worker.worker.config import WorkerConfig

    data = tmp_path / "data"
    data.mkdir()
    stiffness = LinearBeamColumn().elastic_stiffness()
    config = WorkerConfig().model_dump(mode="json")
    config["hardware"]["specimen"] = {"kind": "linear-beam-column", "params": {}, "attached": True}
    config["ramp_hold"].update(RAMP_HOLD)
    config["initial_stiffness"] = stiffness.tolist()
    (data / "worker-config.json").write_text(json.dumps(config))
    (tmp_path / "map.json").write_text(json.dumps(OPENFRESCO_MAP))
    port, binary_port = _free_port(), _free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
               LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
    with open(tmp_path / "serve.log", "ab") as log:
        serve = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(data), "--port", str(port),
             "--clock", "virtual", "--remote-control", "--gateway-port", str(_free_port()),
             "--openfresco-port", str(binary_port), "--openfresco-map", str(tmp_path / "map.json")],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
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
        yield binary_port, float(stiffness[0, 0])
    finally:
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


def test_alpha_os_through_lbcb_om_serve_matches_pure_opensees_within_the_control_error(served_column):
    port, k_xx = served_column
    stiffness = _reported_stiffness(port)
    assert stiffness == pytest.approx(k_xx, rel=1e-9)                    # the Jacobian, before any step
    mass = stiffness * (PERIOD_S / (2 * math.pi)) ** 2
    damping = 2 * DAMPING_RATIO * 2 * math.pi / PERIOD_S
    histories = _run_model(port, stiffness, steps=REAL_STEPS, mass_kg=mass, ground_m_s2=GROUND_M_S2,
                           damping_per_s=damping, timeout_s=900.0)
    hybrid, pure = np.array(histories["hybrid"]), np.array(histories["pure"])
    peak = np.max(np.abs(pure))
    error = np.max(np.abs(hybrid - pure))
    print(f"peak {peak * 1e3:.4f} mm, largest difference {error * 1e6:.2f} µm")
    assert peak > 5e-4                                                   # ~1 mm: the test means something
    assert error < HISTORY_TOLERANCE_M
