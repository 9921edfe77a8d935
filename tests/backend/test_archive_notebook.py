"""The archive as a lab notebook: reopening an interrupted run, one step counter per
run, events with their values, queries not audited, function and playlist records,
units in the exports."""

from __future__ import annotations

import csv
import io
import json
import re

import numpy as np
import pytest

from api_fixtures import SHORT, running_app, wait_until
from backend.services import runs, steps, users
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


def test_a_reopened_run_keeps_one_time_axis_after_the_new_workers_clock_restarted(notebook):
    from backend.runtime.archive import store_chunk
    from backend.runtime.step_store import StepStore
    from backend.services import activities, samples
    from storage_fixtures import journal_entry

    session, admin, run = notebook
    steps.store_journal_entry(session, run.id, journal_entry(1))                  # t = 10 s
    samples.append_chunk(session, run.id, 9.0, 10.5, ["time", "x"], [[9.0, 0.1], [10.5, 0.2]])
    assert runs.interrupt_open_runs(session) == 1
    runs.reopen_run(session, run.id, admin)
    assert run.time_offset_s == 10.5 + runs.REOPEN_GAP_S
    # the new worker's clock: 2 s since it started
    steps.store_journal_entry(session, run.id, {**journal_entry(2), "record": {**journal_entry(2)["record"],
                                                                                 "time": 2.0}})
    assert [s.time_s for s in steps.list_steps(session, run.id).items] == [10.0, 13.5]
    store_chunk(lambda: _Borrowed(session), ["time", "x"], np.array([[2.5, 0.3], [3.0, 0.4]]))
    window = samples.query(session, run.id, 0, 100)
    assert window.rows[:, 0].tolist() == [9.0, 10.5, 14.0, 14.5]                 # one axis, in order
    store = StepStore(_Writer(session), dict, lambda: 0.0, clock=lambda: 4.0)
    store.start_activity(admin, "function", {}, "sine", 3.5)
    store.plan_event("plan-done", {"plan": "function"})
    [(function, _)] = activities.list_activities(session, run.id)
    assert (function.t_start, function.t_end) == (15.0, 15.5)
    assert runs.latest_time(session, run.id) == 15.5


class _Borrowed:
    """A sessionmaker's session as a context manager that leaves the session open."""

    def __init__(self, session):
        self.session = session

    def __enter__(self):
        return self.session

    def __exit__(self, *exc):
        return False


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


# ---- an old database migrated: its steps kept and numbered per run ----------------------------------
def test_the_migration_numbers_each_runs_steps_and_keeps_the_workers_counter(tmp_path):
    from alembic import command
    from sqlalchemy import text

    from backend.db.session import alembic_config, make_engine, upgrade_to_head
    from storage_fixtures import journal_entry, open_session

    url = f"sqlite:///{tmp_path / 'old.sqlite3'}"
    command.upgrade(alembic_config(url), "0004")
    engine = make_engine(url)
    with engine.begin() as connection:          # the 0004 schema: steps.step is the worker's counter
        connection.execute(text("INSERT INTO users (id, username, password_hash, role, created_at, disabled) "
                                "VALUES (1, 'admin', 'x', 'admin', '2026-01-01', 0)"))
        for run_id in (1, 2):
            connection.execute(text("INSERT INTO runs (id, configuration, operator_id, specimen_notes, started_at) "
                                    "VALUES (:id, '{}', 1, '', '2026-01-01')"), {"id": run_id})
        # run 1: mixed steps 1, 2, 3 (the mixed plan's counter) between plain steps 31 and 38
        for seq, (run_id, worker_step) in enumerate([(1, 31), (1, 1), (1, 2), (2, 7), (1, 3), (1, 38)], start=1):
            record = journal_entry(seq)["record"]
            connection.execute(text(
                "INSERT INTO steps (run_id, journal_seq, step, substep, iteration, kind, time_s, target, command, "
                "measured_cartesian, loads, converged, record, created_at) VALUES (:run, :seq, :step, 0, 1, "
                "'step', :t, '[0,0,0,0,0,0]', '[0,0,0,0,0,0]', '[0,0,0,0,0,0]', '[0,0,0,0,0,0]', 1, :record, "
                "'2026-01-01')"), {"run": run_id, "seq": seq, "step": worker_step, "t": 10.0 * seq,
                                    "record": json.dumps(record)})
    engine.dispose()

    upgrade_to_head(url)
    session, engine = open_session(url)
    with session:
        first = steps.list_steps(session, 1).items
        assert [(s.journal_seq, s.step, s.worker_step) for s in first] == [
            (1, 1, 31), (2, 2, 1), (3, 3, 2), (5, 4, 3), (6, 5, 38)]
        assert [(s.step, s.worker_step) for s in steps.list_steps(session, 2).items] == [(1, 7)]
        # the next step stored goes on from the run's own count
        assert steps.store_journal_entry(session, 2, journal_entry(7, step=99))
        assert [(s.step, s.worker_step) for s in steps.list_steps(session, 2).items] == [(1, 7), (2, 99)]
    engine.dispose()


# ---- with the worker: events with their values, queries unaudited, functions and playlists -------------
@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("notebook") / "data") as api:
        yield api


def _idle(api) -> dict:
    return api.wait_status(lambda s: s["phase"] == "idle" and s["journal"]["acked_seq"] == s["journal"]["last_seq"],
                           30.0, "the worker idle, its journal stored")


def _activities(api, run_id: int) -> list[dict]:
    response = api.get(f"/api/runs/{run_id}/activities", "viewer1")
    assert response.status_code == 200, response.text
    return response.json()


def test_command_events_say_their_values_and_queries_are_not_audited(api):
    api.close_runs()
    api.ready("operator1")
    pressures = [e["message"] for e in api.get("/api/events", params={"kind": "command", "limit": 50}).json()
                 if e["data"]["method"] == "pressure"]
    assert pressures[:2] == ["operator1: pressure → high", "operator1: pressure → low"]      # newest first
    run = api.post("/api/runs", "operator1", json={"specimen_name": "notebook"}).json()
    try:
        for query in ("status", "stiffness_status"):
            api.command(query, "operator1")
        api.step([0.002, 0, 0, 0, 0, 0], "operator1")
        api.step([0.002, 0, 0, 0, 0, 0.001], "operator1")
        api.command("jog", "operator1", actuator="X1", delta_m=-0.0005, settings=SHORT)
        _idle(api)
        api.step([0.0] * 6, "operator1")
        events = api.get("/api/events", "viewer1", params={"run_id": run["id"], "kind": "command"}).json()
        messages = [e["message"] for e in reversed(events)]
        # the first step moves x from where the safe start left it (microns off zero)
        assert re.fullmatch(r"operator1: step x → 2\.000 mm \(\+(1\.99\d|2\.00\d)\), others stay", messages[0])
        assert messages[1:3] == ["operator1: step rz → 0.057 deg (+0.057), others stay",
                                 "operator1: jog X1 -0.500 mm"]
        # the jog moved the Cartesian target too: every DOF it changed is named
        assert len(messages) == 4 and messages[3].startswith("operator1: step x → 0.000 mm (")
        assert "rz → 0.000 deg (" in messages[3]
        assert events[-1]["data"]["params"]["target"] == [0.002, 0, 0, 0, 0, 0]      # the full params kept
        everything = api.get("/api/events", params={"kind": "command", "limit": 1000}).json()
        assert not {"status", "stiffness_status"} & {e["data"]["method"] for e in everything}
        steps_page = api.get(f"/api/runs/{run['id']}/steps").json()
        assert [s["step"] for s in steps_page["items"]] == [1, 2, 3, 4]              # the run's own numbers
        assert [s["worker_step"] for s in steps_page["items"]] == sorted(s["worker_step"] for s in steps_page["items"])
    finally:
        api.close_runs()


def test_a_function_and_a_playlist_leave_records_with_their_steps_and_window(api):
    api.close_runs()
    api.ready("operator1")
    # no run open: the function opens the implicit run, as a step would
    api.command("function", "operator1", shape="sine", space="cartesian", amplitude=[0.001, 0, 0, 0, 0, 0],
                frequency_hz=1.0, cycles=2)
    _idle(api)
    run = api.open_run()
    assert run is not None and run["specimen_name"] == runs.IMPLICIT_RUN_NAME
    try:
        [function] = wait_until(lambda: (a := _activities(api, run["id"])) and a[0]["outcome"] and a, 10.0,
                                message="the function's end")
        assert (function["kind"], function["outcome"], function["reason"]) == ("function", "completed", None)
        assert function["summary"] == "sine (cartesian) x ±1.000 mm at 1 Hz, 2 cycles"
        assert function["params"]["amplitude"] == [0.001, 0, 0, 0, 0, 0] and function["steps"] == 0
        assert 1.9 < function["t_end"] - function["t_start"] < 2.6
        window = {"t_from": function["t_start"], "t_to": function["t_end"], "max_points": 100_000}
        samples = wait_until(lambda: (s := api.get(f"/api/runs/{run['id']}/samples", params=window).json())
                             and len(s["rows"]) > 150 and s, 10.0, message="the function's continuous data")
        x = [r[samples["columns"].index("measured_displacement.x")] for r in samples["rows"]]
        assert max(x) - min(x) > 0.0015                                              # the ±1 mm sine is in it
        assert samples["units"][samples["columns"].index("measured_load.Mx")] == "N·m"
        ended = api.get("/api/events", "viewer1", params={"run_id": run["id"], "kind": "activity-end"}).json()
        assert ended[0]["message"] == f"function {function['id']} completed"

        api.command("playlist", "operator1", targets=[{"target": [0.001, 0, 0, 0, 0, 0]}, {"target": [0.0] * 6}])
        _idle(api)
        # its end (the worker's plan-done) may be heard before its last row's step is stored
        playlist = wait_until(lambda: (a := _activities(api, run["id"]))[-1]["outcome"] and a[-1]["steps"] == 2
                              and a[-1], 10.0, message="the playlist's end and both its rows")
        assert (playlist["kind"], playlist["outcome"], playlist["steps"]) == ("playlist", "completed", 2)
        assert playlist["summary"] == "2 rows: (x → 1.000 mm); (x → 0.000 mm)"      # each row against the last
        rows = api.get(f"/api/runs/{run['id']}/steps").json()["items"]
        assert [(s["step"], s["activity_id"]) for s in rows] == [(1, playlist["id"]), (2, playlist["id"])]

        api.command("function", "operator1", shape="triangle", space="cartesian",
                    amplitude=[0, 0, 0.0005, 0, 0, 0], frequency_hz=0.5, cycles=20)
        api.command("cancel", "operator1")
        _idle(api)
        cancelled = wait_until(lambda: (a := _activities(api, run["id"]))[-1]["outcome"] and a[-1], 10.0,
                               message="the cancelled function's end")
        assert (cancelled["outcome"], cancelled["reason"]) == ("cancelled", "cancelled by operator operator1")
        assert cancelled["t_end"] - cancelled["t_start"] < 5.0
    finally:
        api.step([0.0] * 6, "operator1")
        api.close_runs()


def test_csv_exports_carry_units_in_their_headers(api):
    api.close_runs()
    api.ready("operator1")
    run = api.post("/api/runs", "operator1", json={"specimen_name": "units"}).json()
    try:
        api.step([0.001, 0, 0, 0, 0, 0], "operator1")
        header = next(csv.reader(io.StringIO(api.get(f"/api/runs/{run['id']}/export.csv", "viewer1").text)))
        assert header[:5] == ["Time [s]", "Step", "Substep", "Correction Step", "Command Dx [m]"]
        assert {"Rz [rad]", "Fx [N]", "Mz [N·m]", "LVDT X1 [m]", "Load Cell Z3 [N]"} <= set(header)
        document = api.get(f"/api/runs/{run['id']}/export.json", "viewer1").json()
        assert document["units"]["loads"] == ["N", "N", "N", "N·m", "N·m", "N·m"]
        assert document["units"]["time"] == "s"
        assert document["steps"][0]["step"] == 1
        wait_until(lambda: api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 10}).json()["rows"],
                   10.0, message="archived samples")
        exported = api.get(f"/api/runs/{run['id']}/samples.csv", "viewer1", params={"max_points": 50})
        assert exported.status_code == 200 and exported.headers["content-type"].startswith("text/csv")
        assert f'filename="run-{run["id"]}-samples-' in exported.headers["content-disposition"]
        table = list(csv.reader(io.StringIO(exported.text)))
        assert table[0][:2] == ["time [s]", "phase"]
        assert {"stroke.X1 [m]", "force.Z3 [N]", "measured_displacement.rz [rad]", "measured_load.Fx [N]"} <= set(
            table[0])
        assert 1 < len(table) <= 51 and all(len(row) == len(table[0]) for row in table)
        assert api.get(f"/api/runs/{run['id']}/samples.csv", params={"t_from": 5, "t_to": 1}).status_code == 422
        assert api.get("/api/runs/999999/samples.csv", "viewer1").status_code == 404
        assert api.get("/api/runs/999999/activities", "viewer1").status_code == 404
    finally:
        api.step([0.0] * 6, "operator1")
        api.close_runs()


# ---- the end of a function or playlist, from the worker's events ----------------------------------------
class _Writer:
    """The commit writer's interface, running each job at once on one session."""

    def __init__(self, session):
        self.session = session

    def submit(self, work, linger_s: float = 0.0):
        from concurrent.futures import Future

        future = Future()
        future.set_result(work(self.session))
        self.session.commit()
        return future


@pytest.fixture(scope="module")
def migrated_file(tmp_path_factory):
    from storage_fixtures import migrated, open_session

    url = migrated(tmp_path_factory.mktemp("notebook-db") / "template.sqlite3")
    session, engine = open_session(url)
    with session:
        users.ensure_first_admin(session, ADMIN_PASSWORD)
    engine.dispose()            # the last connection checkpoints the WAL into the file
    return url


@pytest.fixture
def notebook(migrated_file, tmp_path):
    from database_choice import copy_of
    from storage_fixtures import open_session

    session, engine = open_session(copy_of(migrated_file, tmp_path / "db.sqlite3"))
    admin = users.get_by_username(session, "admin")
    yield session, admin, runs.start_run(session, admin, {}, specimen_name="probe")
    session.close()
    engine.dispose()


@pytest.mark.parametrize("event, data, outcome, reason", [
    ("plan-done", {"plan": "function"}, "completed", None),
    ("abort", {"reason": "cancelled by the operator", "fault": ""}, "cancelled", "cancelled by the operator"),
    ("abort", {"reason": "cancelled by remote session s1: idle timeout", "fault": ""}, "cancelled",
     "cancelled by remote session s1: idle timeout"),
    ("abort", {"reason": "cancelled by the control handover", "fault": ""}, "cancelled",
     "cancelled by the control handover"),
    ("abort", {"reason": "no backend heartbeat: holding at the measured strokes", "fault": ""}, "cancelled",
     "no backend heartbeat: holding at the measured strokes"),
    ("abort", {"reason": "emergency stop", "fault": "e-stop"}, "faulted", "emergency stop"),
    ("abort", {"reason": "x reaches 40 mm", "fault": ""}, "faulted", "x reaches 40 mm"),      # a limit's hold
])
def test_the_workers_end_of_a_plan_ends_the_running_function(notebook, event, data, outcome, reason):
    from backend.runtime.step_store import StepStore
    from backend.services import activities

    session, admin, run = notebook
    store = StepStore(_Writer(session), dict, lambda: 0.0, clock=lambda: 12.5)
    store.start_activity(admin, "function", {"shape": "sine"}, "sine", 10.0)
    store.plan_event("plan-done", {"plan": "playlist"})              # another plan's end: not this one
    store.plan_event("specimen-attached", {})
    assert activities.running(session) is not None
    store.plan_event(event, data)
    [(ended, count)] = activities.list_activities(session, run.id)
    assert (ended.outcome, ended.reason, ended.t_start, ended.t_end, count) == (outcome, reason, 10.0, 12.5, 0)
    assert activities.running(session) is None


def test_a_new_worker_interrupts_the_function_the_last_one_was_running(notebook):
    from backend.runtime.bridge import WorkerBridge
    from backend.runtime.step_store import StepStore
    from backend.services import activities

    session, admin, run = notebook
    store = StepStore(_Writer(session), dict, lambda: 0.0, clock=lambda: 12.5)
    bridge = WorkerBridge("/nonexistent.sock", store=lambda entry: None, notify=store.plan_event)
    bridge._new_worker(100)                             # the first worker, then a reconnection to it
    store.start_activity(admin, "function", {"shape": "sine"}, "sine", 10.0)
    bridge._new_worker(100)
    assert activities.running(session) is not None
    bridge._new_worker(200)                             # a restarted worker
    [(ended, _)] = activities.list_activities(session, run.id)
    assert ended.outcome == "interrupted" and "restarted (pid 100 → 200)" in ended.reason
    assert activities.running(session) is None


def test_steps_in_a_playlists_window_are_its_rows_and_an_unknown_end_time_ends_it_where_it_began(notebook):
    from backend.runtime.step_store import StepStore
    from backend.services import activities
    from storage_fixtures import journal_entry

    session, admin, run = notebook

    def no_answer():
        raise TimeoutError("the worker did not answer")

    store = StepStore(_Writer(session), dict, lambda: 0.0, clock=no_answer)
    steps.store_journal_entry(session, run.id, journal_entry(1))          # t = 10 s: before it
    store.start_activity(admin, "playlist", {"targets": []}, "2 rows", 15.0)
    steps.store_journal_entry(session, run.id, journal_entry(2))          # t = 20 s: a row
    steps.store_journal_entry(session, run.id, journal_entry(3))          # t = 30 s: a row
    store.plan_event("plan-done", {"plan": "playlist"})
    [(playlist, count)] = activities.list_activities(session, run.id)
    assert (playlist.outcome, playlist.t_end, count) == ("completed", 15.0, 2)
    assert [(s.step, s.activity_id) for s in steps.list_steps(session, run.id).items] == [
        (1, None), (2, playlist.id), (3, playlist.id)]
    # a start whose end was never heard is closed when the next one starts
    store.start_activity(admin, "function", {}, "sine", 40.0)
    store.start_activity(admin, "function", {}, "sine", 50.0)
    outcomes = [(a.outcome, a.reason) for a, _ in activities.list_activities(session, run.id)]
    assert outcomes == [("completed", None), ("interrupted", "a function started before its end was known"),
                        (None, None)]
    assert activities.interrupt_running(session) == 1 and activities.running(session) is None


def test_a_plan_that_ended_before_its_start_was_recorded_is_recorded_ended(notebook):
    from backend.runtime.step_store import StepStore
    from backend.services import activities

    session, admin, run = notebook
    store = StepStore(_Writer(session), dict, lambda: 0.0, clock=lambda: 10.2)
    store.plan_event("plan-done", {"plan": "function"})          # heard first: nothing is running yet
    store.start_activity(admin, "function", {}, "sine", 10.0)
    [(function, _)] = activities.list_activities(session, run.id)
    assert (function.outcome, function.t_start, function.t_end) == ("completed", 10.0, 10.2)
    # a hold heard before a later start is not that start's end
    store.plan_event("abort", {"reason": "cancelled by the operator", "fault": ""})
    store.start_activity(admin, "playlist", {}, "rows", 11.0)
    assert activities.running(session).kind == "playlist"
