"""A lab's shared PostgreSQL database: the oldest schema migrated on both databases, stations
that share one database and own what is theirs, two servers writing into one archive, and the
start-up checks a station makes before it starts on a shared database."""

from __future__ import annotations

import json
from datetime import UTC, datetime

import numpy as np
import pytest
import sqlalchemy as sa
from alembic import command

from api_fixtures import SHORT, running_app
from backend.cli import main
from backend.db.models import LONE_STATION
from backend.db.session import alembic_config, current_revision, head_revision, make_engine, make_sessionmaker
from backend.services import audit, control, hybrid_archive, invitations, runs, samples, steps, users
from database_choice import postgres
from storage_fixtures import ADMIN_PASSWORD, OPERATOR_PASSWORD, journal_entry

MOMENT = datetime(2026, 1, 5, 9, 30)         # naive UTC, as the oldest schema stores its times


def _oldest_schema_rows(url: str) -> None:
    """Rows as revision 0001 held them, written in its own terms (SQL on its tables; ids from
    the database, each the first of its table)."""
    def table(name, *columns):
        return sa.table(name, *(sa.column(c, t) for c, t in columns))

    engine = make_engine(url, foreign_keys=False)
    rows = np.c_[np.arange(4) * 0.25, np.arange(4.0)]
    chunk = {"run_id": 1, "t_start": 0.0, "t_end": 0.75, "count": 4, "columns": ["time", "x"],
             "dtype": "<f8", "compression": "none", "data": rows.astype("<f8").tobytes()}
    record = journal_entry(1)["record"]
    with engine.begin() as connection:
        connection.execute(table("users", ("username", sa.String), ("password_hash", sa.String),
                                 ("role", sa.String), ("created_at", sa.DateTime), ("disabled", sa.Boolean))
                           .insert(), [{"username": "pat", "password_hash": "x", "role": "operator",
                                        "created_at": MOMENT, "disabled": False}])
        connection.execute(table("runs", ("configuration", sa.JSON), ("operator_id", sa.Integer),
                                 ("specimen_notes", sa.Text), ("started_at", sa.DateTime)).insert(),
                           [{"configuration": {"box": "uiuc"}, "operator_id": 1,
                             "specimen_notes": "pier 1", "started_at": MOMENT}])
        connection.execute(table("steps", *((c, sa.Integer) for c in ("run_id", "journal_seq", "step",
                                                                          "substep", "iteration")),
                                 ("kind", sa.String), ("time_s", sa.Float), ("converged", sa.Boolean),
                                 ("created_at", sa.DateTime),
                                 *((c, sa.JSON) for c in ("target", "command", "measured_cartesian", "loads",
                                                          "record"))).insert(),
                           [{"run_id": 1, "journal_seq": 1, "step": 1, "substep": 0, "iteration": 1,
                             "kind": "step", "time_s": 10.0, "converged": True, "created_at": MOMENT,
                             "target": record["target"], "command": record["target"],
                             "measured_cartesian": record["measured"], "loads": record["loads"],
                             "record": {"step": 1}}])
        connection.execute(table("sample_chunks", *((c, sa.Integer) for c in ("run_id", "count")),
                                 ("t_start", sa.Float), ("t_end", sa.Float), ("columns", sa.JSON),
                                 ("dtype", sa.String), ("compression", sa.String), ("data", sa.LargeBinary))
                           .insert(), [chunk])
        connection.execute(table("events", ("time", sa.DateTime), ("kind", sa.String),
                                 ("user_id", sa.Integer), ("run_id", sa.Integer), ("message", sa.Text)).insert(),
                           [{"time": MOMENT, "kind": "run-start", "user_id": 1, "run_id": 1,
                             "message": "run 1 started by pat"}])
        connection.execute(table("control_lease", ("id", sa.Integer), ("holder_id", sa.Integer),
                                 ("since", sa.DateTime)).insert(), [{"id": 1, "holder_id": 1, "since": MOMENT}])
    engine.dispose()


@pytest.mark.parametrize("engine", ["sqlite", "postgresql"])
def test_a_database_made_by_the_oldest_migration_reaches_head_with_its_rows(engine, tmp_path):
    url = f"sqlite:///{tmp_path / 'old.sqlite3'}" if engine == "sqlite" else postgres().new_database()
    command.upgrade(alembic_config(url), "0001")
    _oldest_schema_rows(url)
    command.upgrade(alembic_config(url), "head")
    assert current_revision(url) == head_revision()

    database = make_engine(url)
    with make_sessionmaker(database)() as session:
        (run,) = runs.list_runs(session)
        assert (run.station, run.specimen_notes, run.configuration) == (LONE_STATION, "pier 1", {"box": "uiuc"})
        assert runs.open_run(session).id == 1                  # the lone station's: it reads it as its own
        page = steps.list_steps(session, 1)
        assert page.total == 1 and page.items[0].step == 1 and page.items[0].box == "A"
        window = samples.query(session, 1, 0.0, 1.0)
        assert np.array_equal(np.asarray(window.rows)[:, 1], np.arange(4.0))
        assert control.holder(session).username == "pat"
        assert [e.message for e in audit.list_events(session)] == ["run 1 started by pat"]
        # and the schema takes what the code writes now
        assert steps.store_journal_entry(session, 1, journal_entry(2))
    database.dispose()


# ---- stations sharing one database (the services) ----------------------------------------------------
@pytest.fixture
def two_stations():
    """Sessions of stations "bay-1" and "bay-2" on one new PostgreSQL database, with an operator."""
    url = postgres().new_database()
    command.upgrade(alembic_config(url), "head")
    engine = make_engine(url)
    bay1, bay2 = make_sessionmaker(engine, "bay-1")(), make_sessionmaker(engine, "bay-2")()
    users.ensure_first_admin(bay1, ADMIN_PASSWORD)
    users.create_user(bay1, "operator1", OPERATOR_PASSWORD, role="operator")
    yield bay1, bay2, users.get_by_username(bay1, "operator1"), users.get_by_username(bay2, "operator1")
    bay1.close()
    bay2.close()
    engine.dispose()


def test_each_station_owns_its_open_run_its_lease_its_journal_and_its_events(two_stations):
    bay1, bay2, operator_at_1, operator_at_2 = two_stations
    run1 = runs.start_run(bay1, operator_at_1, {}, specimen_name="pier 1")
    run2 = runs.start_run(bay2, operator_at_2, {}, specimen_name="pier 2")   # not refused: bay-1's is not bay-2's
    assert (run1.station, run2.station) == ("bay-1", "bay-2")
    assert runs.open_run(bay1).id == run1.id and runs.open_run(bay2).id == run2.id
    # Both boxes' journals start at seq 1: both steps are stored (one station's never drops the other's).
    assert steps.store_journal_entry(bay1, run1.id, journal_entry(1))
    assert steps.store_journal_entry(bay2, run2.id, journal_entry(1))
    assert not steps.store_journal_entry(bay2, run2.id, journal_entry(1))  # a redelivery is still one step
    assert steps.count_steps(bay1, run1.id) == steps.count_steps(bay2, run2.id) == 1
    # One operator may hold control of both stations' boxes, each lease its own.
    control.claim(bay1, operator_at_1)
    assert control.holder(bay2) is None
    control.claim(bay2, operator_at_2)
    control.release(bay1, operator_at_1)
    assert control.holder(bay1) is None and control.holder(bay2).username == "operator1"
    # A restart of bay-2 interrupts bay-2's run only.
    assert runs.interrupt_open_runs(bay2) == 1
    bay1.expire_all()
    assert runs.open_run(bay1).id == run1.id
    with pytest.raises(runs.RunNotReopenable, match="bay-2"):
        runs.reopen_run(bay1, run2.id, operator_at_1)
    # Each station's event log is its own; the archive reads every station's runs.
    assert all("run 2" not in e.message for e in audit.list_events(bay1))
    assert {r.id for r in runs.list_runs(bay1)} == {run1.id, run2.id}
    assert [r.id for r in runs.list_runs(bay1, station="bay-2")] == [run2.id]
    assert runs.stations(bay1) == ["bay-1", "bay-2"]
    assert runs.chosen_station(bay1, None) == "bay-1" and runs.chosen_station(bay1, "all") is None


def test_an_invitation_and_a_hybrid_run_are_their_stations(two_stations):
    bay1, bay2, operator_at_1, operator_at_2 = two_stations
    admin = users.get_by_username(bay1, "admin")
    created = invitations.create(bay1, admin, "sponsor", invitations.MIN_LIFETIME * 2)
    assert invitations.preview(bay1, created.token).id == created.invitation.id
    with pytest.raises(invitations.InvitationUnusable, match="not known here"):
        invitations.preview(bay2, created.token)
    assert invitations.list_invitations(bay2) == []
    model = hybrid_archive.load_model(hybrid_archive.EXAMPLES_DIR / "hybrid" / "sdof-elastic" / "model.json")
    run = hybrid_archive.create_run(bay1, operator_at_1, model)
    assert run.station == "bay-1"
    with pytest.raises(hybrid_archive.HybridRunRefused, match="bay-1"):
        hybrid_archive.require_action(bay2, hybrid_archive.get_run(bay2, run.id), "start")
    hybrid_archive.require_action(bay1, run, "start")
    assert hybrid_archive.list_runs(bay2, station="bay-2") == []


# ---- two servers writing into one database -----------------------------------------------------------
def test_two_stations_write_their_runs_into_one_database_and_one_archive_shows_both(tmp_path):
    url = postgres().new_database()
    command.upgrade(alembic_config(url), "head")
    opened = {}
    with running_app(tmp_path / "bay-1", database=url, station_name="bay-1") as bay1, \
            running_app(tmp_path / "bay-2", database=url, station_name="bay-2", shared_database=True) as bay2:
        for name, api, x in (("bay-1", bay1, 2e-3), ("bay-2", bay2, -3e-3)):
            api.ready()
            response = api.post("/api/runs", json={"specimen_name": f"pier at {name}"})
            assert response.status_code == 201, response.text
            opened[name] = response.json()
            api.step([x, 0, 0, 0, 0, 0], settings=SHORT)
        for name, api in (("bay-1", bay1), ("bay-2", bay2)):
            own = api.get("/api/runs").json()
            assert [r["id"] for r in own] == [opened[name]["id"]] and own[0]["station"] == name
        every = bay1.get("/api/runs", params={"station": "all"}).json()
        assert {(r["id"], r["station"]) for r in every} == {(opened[n]["id"], n) for n in opened}
        assert [r["id"] for r in bay1.get("/api/runs", params={"station": "bay-2"}).json()] == [opened["bay-2"]["id"]]
        assert bay2.get("/api/runs/stations").json() == {"this": "bay-2", "stations": ["bay-1", "bay-2"]}
        # Each station's step, measured by its own box, read from either station's archive.
        for name, x in (("bay-1", 2e-3), ("bay-2", -3e-3)):
            page = bay1.get(f"/api/runs/{opened[name]['id']}/steps").json()
            assert page["total"] == 1 and page["items"][0]["measured_cartesian"][0] == pytest.approx(x, abs=5e-5)
        assert bay2.get("/api/runs", params={"station": "bad name!"}).status_code == 422
        bay1.close_runs()
        bay2.close_runs()


# ---- what a station checks before it starts on a shared database --------------------------------------
def test_serve_refuses_a_shared_database_it_cannot_use_and_says_what_to_do(tmp_path, capsys):
    server = postgres()
    empty = server.new_database()

    def serve(*extra) -> str:
        assert main(["serve", "--data-dir", str(tmp_path), "--no-gateway", *extra]) == 2
        return capsys.readouterr().err

    assert "--station-name" in serve("--database-url", empty)
    assert "no schema yet" in serve("--database-url", empty, "--station-name", "bay-1")
    assert "lbcb-om db upgrade" in serve("--database-url", empty, "--station-name", "bay-1")
    unreachable = server.url("nothere").replace(f":{server.port}/", ":1/")
    assert "cannot be reached" in serve("--database-url", unreachable, "--station-name", "bay-1")
    assert "psycopg" in serve("--database-url", "postgresql+psycopg2://x@127.0.0.1/db", "--station-name", "bay-1")
    assert "SQLite or PostgreSQL" in serve("--database-url", "mysql://x@127.0.0.1/db", "--station-name", "bay-1")
    assert "station-name" in serve("--database-url", empty, "--station-name", "bad name!")
    # A database migrated once by the lab's admin is accepted; one past this version is not.
    assert main(["db", "upgrade", "--database-url", empty, "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    assert (document["before"], document["revision"]) == (None, head_revision())
    engine = make_engine(empty)
    with engine.begin() as connection:
        connection.execute(sa.text("UPDATE alembic_version SET version_num = '9999'"))
    engine.dispose()
    assert "newer than this version" in serve("--database-url", empty, "--station-name", "bay-1")
    assert not (tmp_path / "lbcb-om.sqlite3").exists()          # nothing made in the data folder either
