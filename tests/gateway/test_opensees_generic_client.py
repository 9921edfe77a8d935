"""A real OpenSees (openseespy) hybrid simulation through the binary gateway.

A one-storey shear frame (mass m on a spring, a 1 Hz, 0.3 m/s² sine ground
motion) integrated with ``AlphaOS`` and ``algorithm Linear``: its spring is a
``genericClient`` element whose force comes from the box through the gateway.
Its displacement history must match the same model run purely in OpenSees with
the stiffness the gateway reported, within the control error, and each step must
be genericClient's exact sequence (DESIGN §10).

OpenSees runs in a child process: its sockets block without releasing Python's
lock, so it cannot share a process with the server it talks to.
"""

from __future__ import annotations

import json
import subprocess
import sys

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
CONTROL_ERROR_M = 1e-9
STEP_SEQUENCE = [3, 13, 14, 10, 14, 13, 3, 5]

MODEL = """
import json, math, sys
import openseespy.opensees as ops

port, stiffness, steps, dt, mass, alpha = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), \\
    float(sys.argv[4]), float(sys.argv[5]), float(sys.argv[6])

def run(spring):
    ops.wipe()
    ops.model('basic', '-ndm', 1, '-ndf', 1)
    ops.node(1, 0.0)
    ops.node(2, 0.0)
    ops.fix(1, 1)
    ops.mass(2, mass)
    spring()
    ground = [0.3 * math.sin(2 * math.pi * i * dt) for i in range(steps + 2)]
    ops.timeSeries('Path', 1, '-dt', dt, '-values', *ground)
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


def _run_model(port: int, stiffness_n_per_m: float) -> dict:
    args = [port, stiffness_n_per_m, STEPS, DT_S, MASS_KG, ALPHA_OPENSEES]
    done = subprocess.run([sys.executable, "-c", MODEL, *map(str, args)], capture_output=True, text=True,
                          timeout=240)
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
    np.testing.assert_allclose(hybrid, pure, rtol=0, atol=CONTROL_ERROR_M)
    assert len(box.steps) >= STEPS - 1            # one per step (the box sees Alpha-OS's predictor x̃, Eq. 2.9);
    #                                               a first trial at zero does not move it
    assert actions[:2] == [3, 15] and actions[-1] == 99                   # getMass once; DIE on wipe
    body = actions[2:-1]
    assert body == STEP_SEQUENCE * STEPS
    assert box.holds == []
