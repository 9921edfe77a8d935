"""The two-pier skew bridge on a two-box station (examples/hybrid/skew-bridge-two-piers).

The backend runs with two real control workers (boxes A and B of ``station.json``, each its
own RC pier specimen, on the virtual clock); the hybrid run drives pier 1 on box A and pier 2
on box B, both in mixed mode with their axial forces held at the scaled gravity load, piers
3-4 computed. The first :data:`STEPS` steps (through the record's pulse, the piers yielding)
are compared with the same model all numerical: the deck's displacement histories differ by
an RMS within the boxes' displacement control error at prototype scale, and both piers'
axial forces stay within 0.5 % of the held load at every step. The figures are in
docs/hybrid.md ("Two piers on a two-box station").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from api_fixtures import running_app, wait_until
from backend.core.config import Settings
from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.model_file import load_model, parse_model
from backend.runtime.station import install_station
from control_worker.control.ramp_hold import DEFAULT_TOLERANCE_M
from control_worker.station.config import StationConfig
from station_driver import ready_station

EXAMPLE = Path(__file__).resolve().parents[2] / "examples/hybrid/skew-bridge-two-piers"
STEPS = 300
HELD_AXIAL_N = 4365.2
#: The control error at prototype scale: each step converges within the box's x tolerance, / s_d.
CONTROL_ERROR_M = DEFAULT_TOLERANCE_M[0] / 0.026667
#: A loaded machine can starve the backend's heartbeat thread for seconds (the default 2 s
#: timeout then holds a box mid-run); the run itself is what this test is about.
HEARTBEAT_TIMEOUT_S = 10.0
RUN_TIMEOUT_S = 1800.0


def _station() -> StationConfig:
    station = StationConfig.load(EXAMPLE / "station.json")
    boxes = [box.model_copy(update={"worker": box.worker.model_copy(update={"heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S})})
             for box in station.boxes]
    return station.model_copy(update={"boxes": boxes})


def _model(steps: int) -> dict:
    document = load_model(EXAMPLE / "model.json").model_dump(mode="json")
    document["integrator"]["steps"] = steps
    return document


def _all_numerical(document: dict) -> np.ndarray:
    """The deck's history with the experimental piers the same RC pier model computed."""
    document = {**document, "substructures": [dict(sub) for sub in document["substructures"]]}
    for sub in document["substructures"]:
        if sub["kind"] == "experimental":
            for key in ("site", "initial_stiffness", "ramp_hold", "mixed_mode"):
                sub.pop(key, None)
            sub.update(kind="numerical", specimen={"kind": "rc-pier", "params": {}})
    return np.array([record.displacement for record in run(build_simulation(parse_model(document)))])


@pytest.fixture
def api(tmp_path):
    data_dir = tmp_path / "data"
    install_station(Settings(data_dir=data_dir), _station())
    with running_app(data_dir) as api:
        wait_until(lambda: all(b["connected"] for b in api.get("/api/health").json()["boxes"].values()), 60.0,
                   message="box B's worker to connect")
        api.http.headers["Authorization"] = f"Bearer {api.tokens['admin']}"
        ready_station(api.http, ("A", "B"))
        yield api


def test_two_piers_on_two_boxes_follow_the_all_numerical_bridge_and_hold_their_axial_loads(api):
    document = _model(STEPS)
    created = api.post("/api/hybrid/runs", json={"model": document})
    assert created.status_code == 201, created.text
    run_id = created.json()["id"]
    started = api.post(f"/api/hybrid/runs/{run_id}/start")
    assert started.status_code == 200, started.text
    found: dict = {}

    def ended() -> bool:
        found.update(api.get(f"/api/hybrid/runs/{run_id}").json())
        return found["status"] != "running"

    wait_until(ended, RUN_TIMEOUT_S, 0.5, "the two-pier run")
    assert found["status"] == "done", found["error"]
    history = api.get(f"/api/hybrid/runs/{run_id}/steps", params={"limit": 1000}).json()["items"]
    assert [r["index"] for r in history] == list(range(1, STEPS + 1))
    deck = np.array([r["displacement"] for r in history])[:, :2]
    reference = _all_numerical(document)[:, :2]
    assert np.abs(reference[:, 0]).max() > 100 * CONTROL_ERROR_M                   # the pulse: ~100 mm
    rms = np.sqrt(np.mean((deck - reference) ** 2, axis=0))
    assert np.all(rms < CONTROL_ERROR_M), rms
    for pier in ("pier1", "pier2"):
        axial = np.array([r["substructures"][pier]["loads"][2] for r in history])
        assert np.abs(axial - HELD_AXIAL_N).max() < 0.005 * HELD_AXIAL_N, pier
        moved = np.array([r["substructures"][pier]["measured"][0] for r in history])
        assert np.abs(moved).max() > 1.0e-3, pier                                  # each box carried its pier
