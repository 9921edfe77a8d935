"""The calibration through the API: started by an operator in
control, seen by a viewer, accepted by an admin in control, rejected by an
operator in control (REST, or the JSON-RPC command ``calibration_reject``).

The app runs without its worker process; an in-process worker on the virtual
clock answers the bridge's calls, so the test sees the geometry it then uses.
"""

from __future__ import annotations

import concurrent.futures
import json
import uuid

import numpy as np
import pytest

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.calibration.sensitivity import default_paths
from control_worker.geometry import preset
from control_worker.simulation.config import KinematicErrorModel, SimulatedBoxConfig
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig
from control_worker.worker.errors import error_code as _error_code
from control_worker.worker.service import CommandError, Worker

PASSWORD = "calibration-user-password"
LENGTH_ERRORS_M = (0.8e-3, -0.5e-3, 0.3e-3, -0.6e-3, 0.4e-3, -0.2e-3)
CALIBRATE = {"paths_m": (0.4 * default_paths(preset("fifth-scale-left"))).tolist(), "samples": 20,
             "max_iterations": 2, "step": {"ramp_time_s": 0.3, "hold_time_s": 0.05},
             "verification": {"poses": 1, "samples": 5, "step": {"ramp_time_s": 0.3, "hold_time_s": 0.05}}}
# The full method, short: the accept path, not the accuracy (tests/control_worker has that).
CALIBRATE_FULL = {"method": "full", "poses": 24, "samples": 10, "step": {"ramp_time_s": 0.3, "hold_time_s": 0.05},
                  "verification": None}
NAME = "calibrated-box"


class WorkerBridge:
    """The bridge's ``call`` answered by an in-process worker's handlers."""

    connected = True

    def __init__(self, worker: Worker):
        self.worker = worker

    def call(self, method: str, params: dict | None = None, timeout_s: float = 10.0):
        try:
            return self.worker._handlers[method](params or {})
        except CommandError as exc:
            raise WorkerError(exc.code, str(exc)) from None
        except (ValueError, RuntimeError) as exc:
            raise WorkerError(_error_code(exc), str(exc)) from None


class Api:
    def __init__(self, client):
        self.client, self.tokens = client, {}

    def login(self, username: str, password: str) -> None:
        response = self.client.post("/api/auth/login", json={"username": username, "password": password})
        assert response.status_code == 200, response.text
        self.client.cookies.clear()
        self.tokens[username] = response.json()["token"]

    def __call__(self, method: str, path: str, who: str, **kwargs):
        return self.client.request(method, path, headers={"Authorization": f"Bearer {self.tokens[who]}"},
                                   **kwargs)

    def control_to(self, who: str) -> None:
        assert self("POST", "/api/control/claim", "admin",
                    params={"force": "true", "reason": "test set-up"}).status_code == 200
        if who != "admin":
            assert self("POST", "/api/control/release", "admin").status_code == 200
            assert self("POST", "/api/control/claim", who).status_code == 200

    def events(self, kind: str) -> list[dict]:
        return self("GET", "/api/events", "admin", params={"kind": kind, "limit": 1000}).json()


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    path = tmp_path_factory.mktemp("calibration-api")
    config = WorkerConfig(heartbeat_timeout_s=0, box=SimulatedBoxConfig(
        initial_length_errors_m=LENGTH_ERRORS_M, specimen={"kind": "none"},
        errors=KinematicErrorModel(pin_sigma_m=5e-4, lvdt_gain_sigma=2e-3, seed=1)))
    worker = Worker(config, str(path / "w.sock"), f"lbcb-test-{uuid.uuid4().hex[:8]}", path / "journal",
                    clock="virtual")
    worker.runner.auto_balance()
    worker.runner.set_pressure("low")
    worker.runner.set_pressure("high")
    try:
        with app_without_worker(path / "data") as client:
            state = client.app.state
            real = state.bridge
            state.bridge, state.worker_config = WorkerBridge(worker), config
            try:
                api = Api(client)
                api.worker = worker
                api.login("admin", ADMIN_PASSWORD)
                for name, role in (("operator1", "operator"), ("viewer1", "viewer")):
                    created = api("POST", "/api/users", "admin",
                                  json={"username": name, "password": PASSWORD, "role": role})
                    assert created.status_code == 201, created.text
                    api.login(name, PASSWORD)
                saved = api("POST", "/api/configurations", "admin",
                            json={"name": NAME, "document": config.model_dump(mode="json")})
                assert saved.status_code == 201, saved.text
                yield api
            finally:
                state.bridge = real
    finally:
        worker.close()


def _calibrate(api: Api, params: dict = CALIBRATE) -> dict:
    """Start the calibration as the operator in control; run it to its pending result."""
    api.control_to("operator1")
    started = api("POST", "/api/commands/calibrate", "operator1", json=params)
    assert started.status_code == 200, started.text
    worker = api.worker
    for _ in range(400_000):
        if worker.plan is None:
            break
        if worker._computing is not None:       # the full method's design or identification, on its thread
            concurrent.futures.wait([worker._computing], timeout=120)
        worker._tick(worker.clock.wait()[0])
    status = api("GET", "/api/calibration", "viewer1")
    assert status.status_code == 200 and status.json()["state"] == "pending", status.text
    return status.json()


def test_a_viewer_may_not_start_a_calibration(api):
    api.control_to("admin")
    assert api("POST", "/api/commands/calibrate", "viewer1", json=CALIBRATE).status_code == 403
    assert api("POST", "/api/commands/calibrate", "operator1", json=CALIBRATE).status_code == 409   # no control
    assert api.worker.plan is None


def test_accept_needs_an_admin_and_writes_a_version_an_event_and_the_geometry(api):
    result = _calibrate(api)
    versions_before = len(api("GET", f"/api/configurations/{NAME}/versions", "admin").json())
    for who in ("viewer1", "operator1"):
        assert api("POST", "/api/calibration/accept", who, json={"name": NAME}).status_code == 403
    assert api("POST", "/api/calibration/reject", "viewer1").status_code == 403
    assert api("POST", "/api/calibration/accept", "admin", json={"name": NAME}).status_code == 409  # control
    assert len(api("GET", f"/api/configurations/{NAME}/versions", "admin").json()) == versions_before

    api.control_to("admin")
    accepted = api("POST", "/api/calibration/accept", "admin", json={"name": NAME})
    assert accepted.status_code == 200, accepted.text
    lengths = result["initial_lengths_after_m"]
    version = accepted.json()["configuration"]
    assert version["version"] == versions_before + 1
    stored = api("GET", f"/api/configurations/{NAME}", "admin", params={"version": version["version"]}).json()
    assert stored["document"]["calibration"]["initial_lengths_m"] == lengths
    assert {stored["document"]["calibration"][key] for key in ("base_pins_m", "platform_pins_m", "lvdt_gains")} \
        == {None}                       # the six-length method leaves pins and gains as they were
    np.testing.assert_array_equal(api.worker.runner.kinematics.geometry.initial_lengths_m, lengths)
    event = next(e for e in api.events("calibration-accept") if e["data"]["version"] == version["version"])
    assert event["data"]["after"]["calibration"]["initial_lengths_m"] == lengths
    assert event["data"]["before"]["initial_lengths_m"] == result["initial_lengths_before_m"]
    assert api("GET", "/api/calibration", "viewer1").json() == {"state": "none"}
    # nothing pending any more: a second accept is refused and writes nothing
    assert api("POST", "/api/calibration/accept", "admin", json={"name": NAME}).status_code == 409
    assert len(api("GET", f"/api/configurations/{NAME}/versions", "admin").json()) == versions_before + 1


def test_reject_discards_the_pending_calibration(api):
    _calibrate(api)
    api.control_to("admin")
    geometry = api.worker.runner.kinematics.geometry
    rejections = len(api.events("calibration-reject"))
    assert api("POST", "/api/calibration/reject", "admin").status_code == 200
    assert api("GET", "/api/calibration", "viewer1").json() == {"state": "none"}
    assert api.worker.runner.kinematics.geometry is geometry
    assert len(api.events("calibration-reject")) == rejections + 1
    assert api("POST", "/api/calibration/reject", "admin").status_code == 409


def test_accepting_into_an_unknown_configuration_is_404_and_keeps_it_pending(api):
    _calibrate(api)
    api.control_to("admin")
    assert api("POST", "/api/calibration/accept", "admin", json={"name": "no-such-config"}).status_code == 404
    assert api("GET", "/api/calibration", "viewer1").json()["state"] == "pending"
    assert api("POST", "/api/calibration/reject", "admin").status_code == 200


def test_a_bad_csv_import_is_422_and_changes_nothing(api):
    api.control_to("operator1")
    started = api("POST", "/api/commands/calibrate", "operator1", json={**CALIBRATE, "instrument": "import"})
    assert started.status_code == 200, started.text
    worker = api.worker
    while worker.plan is not None:
        worker._tick(worker.clock.wait()[0])
    before = api("GET", "/api/calibration", "viewer1").json()
    assert before["state"] == "awaiting-import"
    assert api("POST", "/api/commands/calibration_import", "viewer1", json={"csv": "x"}).status_code == 403
    refused = api("POST", "/api/commands/calibration_import", "operator1", json={"csv": "stop,x\n0,1\n"})
    assert refused.status_code == 422, refused.text
    assert "first line" in refused.text
    assert api("GET", "/api/calibration", "viewer1").json() == before
    api.control_to("admin")
    assert api("POST", "/api/calibration/reject", "admin").status_code == 200


def test_the_verification_tables_are_in_the_pending_result(api):
    result = _calibrate(api)
    tables = result["verification"]
    assert np.shape(tables["table_4_7_crosstalk"]["before"]) == np.shape(tables["table_4_7_crosstalk"]["after"]) \
        == (6, 6)
    assert len(tables["table_4_8_accuracy"]["percent_full_stroke_after"]) == 6
    assert len(tables["verification_percent_full_stroke_after"]) == 6
    api.control_to("operator1")
    assert api("POST", "/api/calibration/reject", "operator1").status_code == 200


def test_reject_needs_an_operator_in_control_over_rest_and_json_rpc(api):
    _calibrate(api)
    api.control_to("admin")
    for call in (lambda who: api("POST", "/api/calibration/reject", who),
                 lambda who: api("POST", "/api/commands/calibration_reject", who)):
        assert call("viewer1").status_code == 403
        assert call("operator1").status_code == 409                 # the admin holds control
        assert api("GET", "/api/calibration", "viewer1").json()["state"] == "pending"
    with api.client.websocket_connect(f"/ws/commands?token={api.tokens['operator1']}") as ws:
        ws.send_text(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "calibration_reject"}))
        refused = ws.receive_json()
        assert "claim control first" in refused["error"]["message"], refused
        api.control_to("operator1")
        ws.send_text(json.dumps({"jsonrpc": "2.0", "id": 2, "method": "calibration_reject"}))
        assert ws.receive_json()["result"] == {"state": "none"}
    assert api("GET", "/api/calibration", "viewer1").json() == {"state": "none"}
    assert any(e["data"]["method"] == "calibration_reject" for e in api.events("command"))


def test_accepting_a_full_calibration_writes_pins_and_gains_and_the_worker_applies_them(api):
    result = _calibrate(api, CALIBRATE_FULL)
    assert result["method"] == "full"
    api.control_to("admin")
    accepted = api("POST", "/api/calibration/accept", "admin", json={"name": NAME})
    assert accepted.status_code == 200, accepted.text
    version = accepted.json()["configuration"]["version"]
    stored = api("GET", f"/api/configurations/{NAME}", "admin", params={"version": version}).json()
    section = stored["document"]["calibration"]
    assert section == result["calibration_after"] and "instrument_frame" not in section
    daq = api.worker.runner.daq
    assert isinstance(daq, GainCorrectedDaq)
    np.testing.assert_array_equal(daq.gains, section["lvdt_gains"])
    np.testing.assert_array_equal(api.worker.runner.kinematics.geometry.platform_pins_m, section["platform_pins_m"])
    event = next(e for e in api.events("calibration-accept") if e["data"]["version"] == version)
    assert event["data"]["method"] == "full" and event["data"]["instrument_frame"] == result["instrument_frame"]
    # back to the nominal box for the other tests
    document = {**stored["document"], "calibration": None}
    api.worker._load_config({"config": document})
    api.client.app.state.worker_config = WorkerConfig.model_validate(document)
