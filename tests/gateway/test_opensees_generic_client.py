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

OpenSees runs in a child process (``opensees_station``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from binary_client import wait_until
from fakes import FakeRemoteBox
from opensees_station import reported_stiffness, run_model, served_column

from backend.gateway import binary_protocol
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping

STEPS = 300
MASS_KG = 6333.0                  # with 1 kN/mm: a 0.5 s period
GROUND_M_S2_EXACT = 0.3           # a 1 Hz sine: a few mm on the linear-spring box
#: The linear-spring box lands on its target exactly: only rounding is left.
EXACT_M = 1e-9
STEP_SEQUENCE = [3, 13, 14, 10, 14, 13, 3, 5]


@pytest.fixture(scope="module")
def opensees():
    pytest.importorskip("openseespy.opensees", reason="openseespy does not import (pip install openseespy; "
                                                      "Debian needs libblas3)")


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
        stiffness = reported_stiffness(server.port)
        actions.clear()
        histories = run_model(server.port, stiffness, STEPS, MASS_KG, GROUND_M_S2_EXACT)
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


@pytest.fixture
def column(opensees, tmp_path):
    """The served column (``opensees_station.served_column``) with this test's ramp-hold and
    mapping: (binary port, K_xx)."""
    with served_column(tmp_path, RAMP_HOLD, OPENFRESCO_MAP) as served:
        yield served


def test_alpha_os_through_lbcb_om_serve_matches_pure_opensees_within_the_control_error(column):
    port, k_xx = column
    stiffness = reported_stiffness(port)
    assert stiffness == pytest.approx(k_xx, rel=1e-9)                    # the Jacobian, before any step
    mass = stiffness * (PERIOD_S / (2 * math.pi)) ** 2
    damping = 2 * DAMPING_RATIO * 2 * math.pi / PERIOD_S
    histories = run_model(port, stiffness, REAL_STEPS, mass, GROUND_M_S2, damping_per_s=damping, timeout_s=900.0)
    hybrid, pure = np.array(histories["hybrid"]), np.array(histories["pure"])
    peak = np.max(np.abs(pure))
    error = np.max(np.abs(hybrid - pure))
    print(f"peak {peak * 1e3:.4f} mm, largest difference {error * 1e6:.2f} µm")
    assert peak > 5e-4                                                   # ~1 mm: the test means something
    assert error < HISTORY_TOLERANCE_M
