"""The station's API on a two-box station (virtual clock: each box its own worker and plant):
the overview, who may do what, station steps on both boxes, the station e-stop and reset,
the admin's hold-all policy, per-box commands, and a station document refused before a start."""

from __future__ import annotations

import json

import numpy as np
import pytest

from api_fixtures import running_app, wait_until
from backend.cli.serve_cmd import _station_refusal
from backend.core.config import Settings
from backend.runtime.station import install_station, read_station, station_path
from control_worker.station.config import StationConfig

TWO = {"name": "two piers", "boxes": [{"id": "A"}, {"id": "B", "placement": {"position_m": [1.5, 0.0, 0.0]}}]}
SHORT = {"ramp_time_s": 0.3, "hold_time_s": 0.2}


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("station-api") / "data"
    install_station(Settings(data_dir=data_dir), StationConfig.model_validate(TWO))
    with running_app(data_dir, live=True) as api:
        wait_until(lambda: api.get("/api/health").json()["boxes"].get("B", {}).get("connected"), 30.0,
                   message="box B's worker")
        yield api


def _box(api, box, method, who="admin", expect=200, **params):
    response = api.post(f"/api/boxes/{box}/commands/{method}", who, json=params)
    assert response.status_code == expect, f"{box} {method}: {response.status_code} {response.text}"
    return response.json().get("result")


def _wait(api, box, predicate, timeout_s=30.0):
    found = {}

    def check():
        found.update(_box(api, box, "status"))
        return predicate(found)

    wait_until(check, timeout_s, 0.05, f"box {box}")
    return found


def _ready(api):
    assert api.post("/api/control/claim", params={"force": "true", "reason": "test"}).status_code == 200
    for box in ("A", "B"):
        status = _box(api, box, "status")
        if status["fault"]:
            if status["pressure"] != "off":
                _box(api, box, "pressure", state="off")
            _box(api, box, "fault_reset")
        status = _wait(api, box, lambda s: s["phase"] == "idle")
        if status["pressure"] != "high":
            if status["pressure"] != "off":
                _box(api, box, "pressure", state="off")
            _box(api, box, "auto_balance")
            _wait(api, box, lambda s: s["balanced"] and s["phase"] == "idle")
            _box(api, box, "pressure", state="low")
            _box(api, box, "pressure", state="high")


def test_the_overview_shows_every_box(station):
    overview = station.get("/api/station", "viewer1").json()
    assert overview["name"] == "two piers" and [b["id"] for b in overview["boxes"]] == ["A", "B"]
    assert overview["box_states"][1]["placement"]["position_m"] == [1.5, 0.0, 0.0]
    assert all(b["worker"] is not None and b["connected"] for b in overview["box_states"])
    assert overview["hold_all"] is True and overview["coupled"] is False
    assert "B" in station.get("/api/health").json()["boxes"]


def test_who_may_do_what(station):
    station.post("/api/control/release")
    body = {"targets": {"A": [0.001, 0, 0, 0, 0, 0]}}
    assert station.post("/api/station/step", "viewer1", json=body).status_code == 403
    assert station.post("/api/station/step", json=body).status_code == 409            # control first
    assert station.put("/api/station/hold-all", "operator1", json={"hold_all": False}).status_code == 403
    assert station.post("/api/boxes/D/commands/status").status_code == 422
    assert station.post("/api/station/estop", "viewer1").status_code == 403
    assert station.post("/api/station/estop", None).status_code == 401


def test_bad_station_steps_move_nothing(station):
    _ready(station)
    before = {b: _box(station, b, "status")["target_pose"] for b in ("A", "B")}
    for body, status in (({"targets": {"A": [0.001, 0, 0, 0, 0]}}, 422),                 # five numbers
                         ({"targets": {"A": [0, 0, 0, 0, 0, 0]}, "frame": "lab"}, 422),
                         ({"targets": {"A": [0] * 6}, "load_axes": {"A": ["w"]}}, 422),
                         ({"targets": {"A": [0] * 6}, "load_axes": {"B": ["z"]}}, 409),
                         ({"targets": {"A": [0.5, 0, 0, 0, 0, 0], "B": [0] * 6}}, 409)):   # beyond A's limits
        response = station.post("/api/station/step", json=body)
        assert response.status_code == status, (body, response.text)
    assert "box A" in station.post("/api/station/step", json={"targets": {"A": [0.5, 0, 0, 0, 0, 0]}}).json()["detail"]
    after = {b: _box(station, b, "status")["target_pose"] for b in ("A", "B")}
    assert after == before


def test_a_station_step_moves_both_boxes(station):
    _ready(station)
    present = {b: _box(station, b, "status")["target_pose"] for b in ("A", "B")}
    targets = {"A": list(np.add(present["A"], [0.001, 0, 0, 0, 0, 0])),
               "B": list(np.add(present["B"], [0, -0.001, 0, 0, 0, 0]))}
    response = station.post("/api/station/step", json={"targets": targets, "settings": SHORT})
    assert response.status_code == 200, response.text
    result = response.json()
    assert result["converged"] and set(result["boxes"]) == {"A", "B"}
    for box in ("A", "B"):
        measured = _box(station, box, "status")["measured_pose"]
        assert np.allclose(measured[:3], targets[box][:3], atol=2e-5), (box, measured)


def test_the_station_estop_stops_every_box_and_the_reset_clears_them(station):
    _ready(station)
    response = station.post("/api/station/estop", "operator1")
    assert response.status_code == 200, response.text
    assert set(response.json()["result"]) == {"A", "B"}
    for box in ("A", "B"):
        status = _wait(station, box, lambda s: s["fault"] == "e-stop")
        assert status["pressure"] == "off"
    assert station.post("/api/station/reset").status_code == 200
    assert not any(_box(station, b, "status")["fault"] for b in ("A", "B"))


def test_one_box_estop_holds_the_other(station):
    _ready(station)
    _box(station, "A", "estop", "operator1")
    status_b = _wait(station, "B", lambda s: bool(s["fault"]))
    assert "box A" in status_b["fault_reason"] and status_b["pressure"] == "high"
    assert station.post("/api/station/reset").status_code == 200


def test_the_hold_all_policy_is_the_admins_and_kept(station):
    response = station.put("/api/station/hold-all", json={"hold_all": False})
    assert response.status_code == 200 and response.json() == {"hold_all": False}
    assert json.loads(station_path(station.settings).read_text())["hold_all"] is False
    assert station.get("/api/station").json()["hold_all"] is False
    _ready(station)
    _box(station, "A", "estop", "operator1")
    _wait(station, "A", lambda s: s["fault"] == "e-stop")
    assert not _box(station, "B", "status")["fault"]               # independent boxes: B goes on
    assert station.put("/api/station/hold-all", json={"hold_all": True}).status_code == 200
    assert station.post("/api/station/reset").status_code == 200


def test_a_station_document_is_checked_before_a_start(tmp_path):
    fresh = Settings(data_dir=tmp_path / "new" / "data", worker_clock="virtual")
    assert _station_refusal(fresh, None) is None                 # a first start: one box, the default
    assert read_station(fresh).ids == ["A"]
    settings = Settings(data_dir=tmp_path / "data", worker_clock="virtual")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"boxes": [{"id": "A"}, {"id": "A"}]}))
    assert "box ids are unique" in _station_refusal(settings, bad)
    bad.write_text("{not json")
    assert "not JSON" in _station_refusal(settings, bad)
    assert "No such file" in _station_refusal(settings, tmp_path / "absent.json")
    coupled = tmp_path / "coupled.json"
    coupled.write_text(json.dumps({"boxes": [{"id": "A"}, {"id": "B"}],
                                   "specimen": {"kind": "stiffness-matrix", "stiffness": np.eye(12).tolist()}}))
    assert "real-time clock" in _station_refusal(settings, coupled)
    assert not (tmp_path / "data" / "station.json").exists()      # nothing written
    good = tmp_path / "two.json"
    good.write_text(json.dumps(TWO))
    assert _station_refusal(settings, good) is None
    assert read_station(settings).ids == ["A", "B"]


def test_each_box_has_its_settings(station):
    _ready(station)
    assert station.get("/api/boxes/B/settings/limits", "viewer1").json()["stroke"]["upper"]
    document = station.get("/api/boxes/B/settings", "viewer1").json()
    document["ramp_hold"]["ramp_time_s"] = 1.25
    assert station.put("/api/boxes/B/settings", "viewer1", json=document).status_code == 403
    response = station.put("/api/boxes/B/settings", json=document)
    assert response.status_code == 200, response.text
    assert station.get("/api/boxes/B/settings").json()["ramp_hold"]["ramp_time_s"] == 1.25
    assert station.get("/api/settings").json()["ramp_hold"]["ramp_time_s"] != 1.25          # A untouched
    whole = station.get("/api/station/document").json()
    assert whole["boxes"][1]["worker"]["ramp_hold"]["ramp_time_s"] == 1.25
    bad = {**document, "ramp_hold": {"ramp_time_s": -1}}
    assert station.put("/api/boxes/B/settings", json=bad).status_code == 422
    assert station.get("/api/boxes/B/settings").json()["ramp_hold"]["ramp_time_s"] == 1.25


def test_a_saved_configuration_loads_into_one_box(station):
    _ready(station)
    document = station.get("/api/boxes/B/settings").json()
    document["ramp_hold"]["hold_time_s"] = 0.75
    saved = station.post("/api/configurations", json={"name": "box-b-slow-hold", "document": document})
    assert saved.status_code == 201, saved.text
    loaded = station.post("/api/configurations/box-b-slow-hold/load", params={"box": "B"})
    assert loaded.status_code == 200, loaded.text
    assert station.get("/api/boxes/B/settings").json()["ramp_hold"]["hold_time_s"] == 0.75
    assert station.get("/api/settings").json()["ramp_hold"]["hold_time_s"] != 0.75
    assert station.post("/api/configurations/box-b-slow-hold/load", params={"box": "D"}).status_code == 422
