"""A hybrid run on the backend's own box survives a kill -9 of the backend.

A real ``lbcb-om serve --clock virtual`` (its worker and the simulated box with the
aluminium column) runs an SDOF whose spring is the column, as a local experimental
substructure: once from start to end, then again with the backend killed mid-record,
restarted (it adopts the worker, which held the box) and the run resumed from its
last committed step. Both histories agree within the control error.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np
import pytest

from backend.services.hybrid_archive import EXAMPLES_DIR
from control_worker.control.ramp_hold import DEFAULT_TOLERANCE_M
from control_worker.simulation.specimens import make_specimen
from control_worker.worker.config import WorkerConfig
from test_serve_e2e import PASSWORD, Server, _kill_leftovers, _prepare

STEPS = 80
KILLED_AFTER = 30                   # committed steps before the kill
DISPLACEMENT_SCALE = 0.2            # box m per prototype m
COLUMN = {"kind": "linear-beam-column", "params": {}}
#: Hybrid steps are small: a short ramp and hold (as the simulated site's defaults).
RAMP_HOLD = {"ramp_time_s": 0.05, "hold_time_s": 0.01, "integrator_gain_per_s": 50.0, "settle_window": 10}


#: The column's elastic stiffness at the control point, entered in the worker configuration
#: (mixed_mode.initial_stiffness) as a lab would: the box's first K, never read from its model.
COLUMN_K = make_specimen(COLUMN["kind"]).elastic_stiffness()


def _column_stiffness() -> float:
    """The aluminium column's elastic x stiffness at the control point, N/m."""
    return COLUMN_K[0][0]


def _model() -> dict:
    """6333 kg on the column scaled to 1.0e6 N/m (T = 0.5 s), 5 % damping, El Centro ×5 for
    0.8 s: about 5 mm at prototype scale, 1 mm at the box (the column stays elastic)."""
    force_scale = 1.0e6 / (DISPLACEMENT_SCALE * _column_stiffness())
    record = EXAMPLES_DIR / "ground-motions" / "ImperialValley1940_ElCentroArray9_180.AT2"
    return {
        "name": "sdof on the backend's column", "dofs": ["x"], "mass": [6333.0], "stiffness": [[0.0]],
        "damping": [[7958.01]], "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": STEPS},
        "ground_motion": {"components": [{"file": str(record), "format": "at2", "scale": 5.0, "direction": [1.0]}]},
        "substructures": [{"name": "column", "kind": "experimental", "dofs": ["x"], "site": {"kind": "local"},
                           "mapping": {"transform": {"x": [1.0]}, "displacement_scale": DISPLACEMENT_SCALE,
                                       "force_scale": force_scale},
                           "ramp_hold": RAMP_HOLD}],
    }


class VirtualServer(Server):
    """``lbcb-om serve --clock virtual --no-gateway`` with the aluminium column on the box."""

    def start(self) -> None:
        config = self.data_dir / "worker-config.json"
        if not config.exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            config.write_text(WorkerConfig.model_validate({"box": {"specimen": COLUMN}, "mixed_mode": {
                "initial_stiffness": COLUMN_K.tolist()}}).model_dump_json())
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
                   LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
        log = open(self.data_dir.parent / f"serve-{self.port}.log", "ab")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(self.data_dir), "--port", str(self.port),
             "--clock", "virtual", "--no-gateway"], env=env, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
        self.wait(lambda h: h["status"] == "ok", timeout_s=60)


@pytest.fixture
def server(tmp_path):
    srv = VirtualServer(tmp_path / "data")
    yield srv
    srv.stop()
    _kill_leftovers(srv.settings)


def _wait_run(client, run_id: int, predicate, timeout_s: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        run = client.get(f"/api/hybrid/runs/{run_id}").json()
        if predicate(run):
            return run
        time.sleep(0.05)
    raise TimeoutError(f"hybrid run {run_id}: {run}")


def _history(client, run_id: int) -> list[dict]:
    page = client.get(f"/api/hybrid/runs/{run_id}/steps", params={"limit": 1000}).json()
    return page["items"]


def _run(client, model: dict) -> int:
    created = client.post("/api/hybrid/runs", json={"model": model})
    assert created.status_code == 201, created.text
    run_id = created.json()["id"]
    started = client.post(f"/api/hybrid/runs/{run_id}/start")
    assert started.status_code == 200, started.text
    return run_id


def test_a_run_interrupted_by_a_kill_9_resumes_to_the_uninterrupted_result(server):
    server.start()
    client = server.client()
    _prepare(client)                                         # control, a run, balanced, pressure high
    model = _model()
    reference = _run(client, model)
    done = _wait_run(client, reference, lambda r: r["status"] in ("done", "failed"))
    assert done["status"] == "done", done["error"]
    # the same record again, the backend killed part-way
    interrupted = _run(client, model)
    _wait_run(client, interrupted, lambda r: r["step"] >= KILLED_AFTER or r["status"] != "running")
    server.kill9()
    server.start()                                           # adopts the worker, which held the box
    client = server.client()
    found = client.get(f"/api/hybrid/runs/{interrupted}").json()
    assert found["status"] == "interrupted", found
    assert KILLED_AFTER <= found["step"] < STEPS
    resumed = client.post(f"/api/hybrid/runs/{interrupted}/resume")
    assert resumed.status_code == 200, resumed.text
    finished = _wait_run(client, interrupted, lambda r: r["status"] in ("done", "failed"))
    assert finished["status"] == "done", finished["error"]
    first, second = _history(client, reference), _history(client, interrupted)
    assert [r["index"] for r in second] == list(range(1, STEPS + 1))      # every step once
    d_first = np.array([r["displacement"][0] for r in first])
    d_second = np.array([r["displacement"][0] for r in second])
    # the control error: each step converges within the box's tolerance, s_d smaller than the prototype's
    control_error_m = DEFAULT_TOLERANCE_M[0] / DISPLACEMENT_SCALE
    assert np.abs(d_first).max() > 20 * control_error_m        # a response well above that error
    assert np.abs(d_second - d_first).max() < control_error_m
