"""The dashboard's shell on the backend: the page and its static files served
without a login, the watcher count in telemetry samples, and the diff between
two versions of a configuration."""

from __future__ import annotations

import asyncio
import json

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from backend.api.routes import frontend
from backend.api.security import HttpSecurityMiddleware
from backend.runtime import telemetry
from backend.services import configurations
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from control_worker.worker.config import WorkerConfig


@pytest.fixture
def client(tmp_path):
    (tmp_path / "js" / "core").mkdir(parents=True)
    (tmp_path / "css").mkdir()
    (tmp_path / "index.html").write_text("<!doctype html><title>LBCB</title>")
    (tmp_path / "js" / "core" / "api.js").write_text("export const api = {};")
    (tmp_path / "css" / "app.css").write_text("body {}")
    (tmp_path / "secret.txt").write_text("not served")
    app = FastAPI()
    frontend.install(app, tmp_path)
    app.add_middleware(HttpSecurityMiddleware)
    return TestClient(app)


def test_the_page_and_its_modules_are_served_with_their_types_and_revalidated(client):
    page = client.get("/")
    assert page.status_code == 200 and "<title>LBCB</title>" in page.text
    assert page.headers["content-type"].startswith("text/html")
    script = client.get("/js/core/api.js")
    assert script.status_code == 200 and script.text == "export const api = {};"
    assert script.headers["content-type"].split(";")[0] in {"text/javascript", "application/javascript"}
    assert client.get("/css/app.css").headers["content-type"].startswith("text/css")
    for response in (page, script):
        assert response.headers["cache-control"] == "no-cache"
        assert response.headers["x-frame-options"] == "DENY"        # the e-stop cannot be framed


def test_only_the_static_folders_are_served(client):
    assert client.get("/secret.txt").status_code == 404
    assert client.get("/js/../secret.txt").status_code == 404
    assert client.get("/js/%2e%2e/secret.txt").status_code == 404
    assert client.get("/vendor/nothing.js").status_code == 404      # a missing folder: 404, not a crash


def test_the_repository_dashboard_is_the_one_served():
    assert (frontend.FRONTEND_DIR / "index.html").is_file()
    assert (frontend.FRONTEND_DIR / "js" / "app.js").is_file()


class _FakeReader:
    def snapshot(self):
        return {"time": 1.0, "period_s": 1e-3}


def test_every_sample_says_how_many_are_watching():
    async def scenario() -> list[dict]:
        hub = telemetry.TelemetryHub("unused", read_rate_hz=100.0)
        hub.reader = lambda: _FakeReader()
        watchers = [hub.subscribe(["time"], rate_hz=20.0) for _ in range(3)]
        task = asyncio.create_task(hub.run())
        messages = [json.loads(await asyncio.wait_for(w.queue.get(), 2.0)) for w in watchers]
        hub.unsubscribe(watchers[0])
        while True:                                          # one read after the unsubscription
            message = json.loads(await asyncio.wait_for(watchers[1].queue.get(), 2.0))
            if message["watchers"] == 2:
                break
        messages.append(message)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return messages

    messages = asyncio.run(asyncio.wait_for(scenario(), 5.0))
    assert [m["watchers"] for m in messages] == [3, 3, 3, 2]
    assert all(m["type"] == "sample" and m["values"] == {"time": 1.0} for m in messages)


# ---- configuration diffs (the settings page's "diff between two versions") ----------------------------
def test_a_diff_names_every_changed_leaf_by_its_path():
    a = {"ramp_hold": {"ramp_time_s": 3.0, "tolerance_m": [1e-5, 2e-5]}, "limits": None, "gone": 1}
    b = {"ramp_hold": {"ramp_time_s": 2.0, "tolerance_m": [1e-5, 3e-5]}, "limits": {"x": 1}, "new": True}
    assert configurations.diff_documents(a, b) == [
        {"path": "ramp_hold.ramp_time_s", "a": 3.0, "b": 2.0},
        {"path": "ramp_hold.tolerance_m[1]", "a": 2e-5, "b": 3e-5},
        {"path": "limits", "a": None, "b": {"x": 1}},
        {"path": "gone", "a": 1, "b": None, "missing": "b"},
        {"path": "new", "a": None, "b": True, "missing": "a"},
    ]
    assert configurations.diff_documents(a, a) == []
    assert configurations.diff_documents({"n": 1}, {"n": 1.0}) == [{"path": "n", "a": 1, "b": 1.0}]
    assert configurations.diff_documents({"v": [1, 2]}, {"v": [1]}) == [{"path": "v", "a": [1, 2], "b": [1]}]


@pytest.fixture(scope="module")
def api_client(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("shell-api") / "data") as client:
        response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
        assert response.status_code == 200, response.text
        client.cookies.clear()
        client.headers["Authorization"] = f"Bearer {response.json()['token']}"
        yield client


def test_the_diff_route_compares_two_saved_versions(api_client):
    document = WorkerConfig().model_dump(mode="json")
    changed = {**document, "ramp_hold": {**document["ramp_hold"], "hold_time_s": 1.5}}
    for doc in (document, changed, changed):
        assert api_client.post("/api/configurations", json={"name": "diffed", "document": doc}).status_code == 201
    answer = api_client.get("/api/configurations/diffed/diff", params={"a": 1, "b": 2})
    assert answer.status_code == 200, answer.text
    assert answer.json() == {"name": "diffed", "a": 1, "b": 2, "changes": [
        {"path": "ramp_hold.hold_time_s", "a": document["ramp_hold"]["hold_time_s"], "b": 1.5}]}
    latest = api_client.get("/api/configurations/diffed/diff").json()      # the latest against the one before
    assert (latest["a"], latest["b"], latest["changes"]) == (2, 3, [])
    assert api_client.get("/api/configurations/diffed/diff", params={"a": 1, "b": 9}).status_code == 404
    assert api_client.get("/api/configurations/nothing/diff").status_code == 404
    assert api_client.get("/api/configurations/diffed/diff", params={"a": 0}).status_code == 422
