"""The dashboard's shell on the backend: the page and its static files served
without a login, and the watcher count in telemetry samples."""

from __future__ import annotations

import asyncio
import json

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from backend.api.routes import frontend
from backend.api.security import HttpSecurityMiddleware
from backend.runtime import telemetry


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
