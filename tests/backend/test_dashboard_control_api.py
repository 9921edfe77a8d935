"""What the control page reads besides the worker commands: the limits
in force, for the function generator's preview, and the calibration's default paths."""

from __future__ import annotations

import pytest

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from control_worker.calibration.sensitivity import default_paths
from control_worker.limit_settings import LimitSettings
from control_worker.worker.config import WorkerConfig


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("control-api") / "data") as client:
        response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
        assert response.status_code == 200, response.text
        client.cookies.clear()
        client.headers["Authorization"] = f"Bearer {response.json()['token']}"
        yield client


def test_the_limits_in_force_are_the_presets_defaults_when_the_configuration_has_none(client):
    config = client.app.state.worker_config
    assert config.limits is None
    answer = client.get("/api/settings/limits")
    assert answer.status_code == 200, answer.text
    assert answer.json() == LimitSettings.for_preset(config.hardware.preset).model_dump(mode="json")


def test_the_limits_in_force_are_the_configurations_own_when_it_has_them(client):
    state = client.app.state
    before = state.worker_config
    tight = LimitSettings.for_preset(before.hardware.preset).model_dump(mode="json")
    tight["displacement"]["upper"][0] = 0.002
    state.worker_config = WorkerConfig.model_validate({**before.model_dump(mode="json"), "limits": tight})
    try:
        assert client.get("/api/settings/limits").json()["displacement"]["upper"][0] == 0.002
    finally:
        state.worker_config = before


def test_the_calibration_paths_are_table_4_1_for_the_box_in_use(client):
    answer = client.get("/api/calibration/paths")
    assert answer.status_code == 200, answer.text
    expected = default_paths(client.app.state.worker_config.geometry())
    assert answer.json()["paths_m"] == expected.tolist()


def test_both_need_a_login(client):
    for path in ("/api/settings/limits", "/api/calibration/paths"):
        assert client.get(path, headers={"Authorization": ""}).status_code == 401
