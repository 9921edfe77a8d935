"""The archive as a lab notebook: reopening an interrupted run, one step counter per
run, events with their values, queries not audited, function and playlist records,
units in the exports."""

from __future__ import annotations

from backend.services import runs, users
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker


def _restart(client) -> None:
    """What a start with a new worker does to the open run (``backend.app``'s lifespan)."""
    with client.app.state.sessionmaker() as session:
        assert runs.interrupt_open_runs(session) == 1


def _login(client, username="admin", password=ADMIN_PASSWORD) -> dict:
    response = client.post("/api/auth/login", json={"username": username, "password": password})
    client.cookies.clear()
    assert response.status_code == 200, response.text
    return {"Authorization": f"Bearer {response.json()['token']}"}


# ---- reopening an interrupted run -------------------------------------------------------------------
def test_a_run_interrupted_by_a_restart_is_reopened_once_and_audited(tmp_path):
    data = tmp_path / "data"
    with app_without_worker(data) as client:
        admin = _login(client)
        assert client.post("/api/users", headers=admin, json={
            "username": "operator1", "password": "operator-password-1", "role": "operator"}).status_code == 201
        assert client.post("/api/control/claim", headers=admin).status_code == 200
        run = client.post("/api/runs", headers=admin, json={"specimen_name": "pier-7"}).json()
        _restart(client)
    with app_without_worker(data) as client:
        admin, operator = _login(client), _login(client, "operator1", "operator-password-1")
        interrupted = client.get(f"/api/runs/{run['id']}", headers=admin).json()
        assert interrupted["exit_status"] == "interrupted"
        # needs control, like starting a run
        refused = client.post(f"/api/runs/{run['id']}/reopen", headers=operator)
        assert refused.status_code == 409 and "does not hold control" in refused.json()["detail"]
        assert client.post("/api/control/claim", headers=admin).status_code == 200
        # another (explicit) run open: refused, and nothing changes
        other = client.post("/api/runs", headers=admin, json={"specimen_name": "other"}).json()
        refused = client.post(f"/api/runs/{run['id']}/reopen", headers=admin)
        assert refused.status_code == 409
        assert refused.json()["detail"] == f"run {other['id']} is open: stop it before reopening run {run['id']}"
        assert client.get(f"/api/runs/{run['id']}", headers=admin).json() == interrupted
        # a run that was not interrupted: refused
        assert client.post("/api/runs/stop", headers=admin, json={"exit_status": "aborted"}).status_code == 200
        refused = client.post(f"/api/runs/{other['id']}/reopen", headers=admin)
        assert refused.status_code == 409 and "ended aborted, not interrupted" in refused.json()["detail"]
        assert client.post("/api/runs/999999/reopen", headers=admin).status_code == 404

        reopened = client.post(f"/api/runs/{run['id']}/reopen", headers=admin)
        assert reopened.status_code == 200, reopened.text
        assert reopened.json() | {"stopped_at": None} == reopened.json()
        assert (reopened.json()["exit_status"], reopened.json()["specimen_name"]) == (None, "pier-7")
        open_ids = [r["id"] for r in client.get("/api/runs", headers=admin).json() if r["stopped_at"] is None]
        assert open_ids == [run["id"]]
        again = client.post(f"/api/runs/{run['id']}/reopen", headers=admin)
        assert again.status_code == 409 and again.json()["detail"] == f"run {run['id']} is open already"
        events = client.get("/api/events", headers=admin, params={"run_id": run["id"]}).json()
        reopen = next(e for e in events if e["kind"] == "run-reopen")
        assert reopen["message"] == f"run {run['id']} reopened by admin (it was interrupted)"
        assert reopen["data"]["interrupted"]["reason"] == interrupted["reason"]
        viewer_kinds = {e["kind"] for e in client.get("/api/events", headers=operator).json()}
        assert "run-reopen" in viewer_kinds


def test_reopening_closes_the_implicit_run_that_caught_steps_since_the_restart(tmp_path):
    data = tmp_path / "data"
    with app_without_worker(data) as client:
        admin = _login(client)
        assert client.post("/api/control/claim", headers=admin).status_code == 200
        run = client.post("/api/runs", headers=admin, json={"specimen_name": "pier-7"}).json()
        _restart(client)
    with app_without_worker(data) as client:
        admin = _login(client)
        assert client.post("/api/control/claim", headers=admin).status_code == 200
        with client.app.state.sessionmaker() as session:                    # a step arrived since
            implicit = runs.start_run(session, users.get_by_username(session, "admin"), {},
                                      specimen_name=runs.IMPLICIT_RUN_NAME).id
        reopened = client.post(f"/api/runs/{run['id']}/reopen", headers=admin)
        assert reopened.status_code == 200, reopened.text
        closed = client.get(f"/api/runs/{implicit}", headers=admin).json()
        assert closed["exit_status"] == "success" and closed["reason"] == f"superseded by the reopened run {run['id']}"
