"""What a page needs to explain a restart: ``/api/health``'s ``boot`` (the backend's boot
id and start, the worker's pid and start, the runs this start closed as interrupted) and
the favicon the dashboard links."""

from __future__ import annotations

import time
from types import SimpleNamespace

from backend.api.routes import frontend, health
from backend.core.config import Settings
from backend.runtime.supervisor import WorkerSupervisor
from backend.services import runs as run_service
from backend.services import users as user_service
from backend_app_fixtures import app_without_worker


def _run(session, name: str):
    admin = user_service.get_by_username(session, "admin")
    return run_service.start_run(session, admin, {}, specimen_name=name)


def test_health_names_this_backend_and_the_runs_its_start_interrupted(tmp_path, monkeypatch):
    with app_without_worker(tmp_path / "data") as client:
        boot = client.get("/api/health").json()["boot"]
        assert boot["backend"]["id"] == health.BOOT_ID and len(boot["backend"]["id"]) == 32
        assert boot["backend"]["started_at"].startswith(time.strftime("%Y-", time.gmtime(health.BOOTED_AT)))
        assert 0 <= boot["backend"]["uptime_s"] < time.time() - health.BOOTED_AT + 1
        # an external worker (no supervisor): neither its pid nor its start is known here
        assert boot["worker"] == {"pid": None, "adopted": False, "started_at": None, "uptime_s": None}
        assert boot["interrupted_runs"] == []

        sessionmaker = client.app.state.sessionmaker
        with sessionmaker() as session:
            before = _run(session, "closed before this start").id
            run_service.interrupt_open_runs(session)
        monkeypatch.setattr(health, "BOOTED_AT", time.time() + 0.01)       # the start comes after it
        time.sleep(0.02)
        with sessionmaker() as session:
            implicit = _run(session, run_service.IMPLICIT_RUN_NAME).id
            run_service.interrupt_open_runs(session)
            interrupted = _run(session, "specimen A").id
            run_service.interrupt_open_runs(session)
        listed = client.get("/api/health").json()["boot"]["interrupted_runs"]
        assert listed == [interrupted], (before, implicit, interrupted)

        with sessionmaker() as session:
            admin = user_service.get_by_username(session, "admin")
            run_service.reopen_run(session, interrupted, admin)
        assert client.get("/api/health").json()["boot"]["interrupted_runs"] == []


def test_the_supervisor_tells_the_pid_and_start_of_the_worker_it_runs(tmp_path, monkeypatch):
    supervisor = WorkerSupervisor(Settings(data_dir=tmp_path))
    assert (supervisor.pid, supervisor.started_at) == (None, None)
    monkeypatch.setattr("subprocess.Popen", lambda *args, **kwargs: SimpleNamespace(pid=4321))
    supervisor._spawn()
    assert supervisor.pid == 4321 and abs(supervisor.started_at - time.time()) < 5
    supervisor.adopted_pid = 999          # a worker adopted from the previous backend
    assert supervisor.pid == 999


def test_the_favicon_is_served_as_svg():
    from fastapi import FastAPI
    from fastapi.testclient import TestClient

    app = FastAPI()
    frontend.install(app)
    response = TestClient(app).get("/favicon.svg")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("image/svg+xml")
    assert response.text.lstrip().startswith("<svg") and response.headers["cache-control"] == "no-cache"
    assert 'href="favicon.svg"' in (frontend.FRONTEND_DIR / "index.html").read_text()
