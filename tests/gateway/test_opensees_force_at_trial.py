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
(``opensees_station``).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from opensees_station import reported_stiffness, run_model, served_column

STEPS = 200
PERIOD_S = 0.5
#: The sweep's ground acceleration and its frequencies (through the frame's 2 Hz), m/s², Hz.
SWEEP_M_S2 = 0.027
SWEEP_HZ = (1.0, 3.0)
PEAK_M = (1.0e-3, 1.6e-3)         # ~1.3 mm: the column elastic, the box's bands far off
CORRECTED_NRMS = 0.02
MEASURED_NRMS_AT_LEAST = 0.05
#: Short virtual ramps and holds (the step's time is not what this test is about); the stroke
#: tolerances are the defaults, 20 µm in x: the error the correction is for.
RAMP_HOLD = {"ramp_time_s": 0.1, "hold_time_s": 0.05}


@pytest.fixture(scope="module")
def opensees():
    pytest.importorskip("openseespy.opensees", reason="openseespy does not import (pip install openseespy; "
                                                      "Debian needs libblas3)")


def _sweep(folder, force: str) -> dict:
    """One hybrid sweep through a fresh serve with the mapping's ``force``: its figures."""
    with served_column(folder, RAMP_HOLD, {"element_dofs": 2, "transform": {"x": [-1, 1]}, "force": force}) \
            as (port, _k_xx):
        stiffness = reported_stiffness(port)
        mass = stiffness * (PERIOD_S / (2 * math.pi)) ** 2
        histories = run_model(port, stiffness, STEPS, mass, SWEEP_M_S2, sweep_hz=SWEEP_HZ, timeout_s=600.0)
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
