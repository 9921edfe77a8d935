"""The Alembic migrations: the schema they build, WAL mode, upgrade and downgrade with data."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from backend.db.models import Base
from backend.db.session import current_revision, downgrade, make_engine, migrations_dir, upgrade_to_head
from backend.services import audit, auth, configurations, control, runs, samples, steps, users
from storage_fixtures import ADMIN_PASSWORD, OPERATOR_PASSWORD, journal_entry, migrated, open_session

REPO = Path(__file__).resolve().parents[2]
TABLES = ("users", "login_sessions", "configurations", "runs", "steps", "sample_chunks", "events",
          "control_lease")


def populate(url: str) -> None:
    """One or more rows in every table, through the services."""
    session, engine = open_session(url)
    with session:
        assert users.ensure_first_admin(session, ADMIN_PASSWORD) is None
        operator = users.create_user(session, "operator1", OPERATOR_PASSWORD, role="operator")
        auth.login(session, "operator1", OPERATOR_PASSWORD)
        control.claim(session, operator)
        config = configurations.save(session, "pier", {"box": "uiuc", "gains": [1.0, 2.0]}, user=operator)
        run = runs.start_run(session, operator, config.document, "cracks at 2 mm",
                             configuration_id=config.id, specimen_name="RC pier 1")
        assert steps.store_journal_entry(session, run.id, journal_entry(1))
        assert steps.store_journal_entry(session, run.id, journal_entry(2, kind="mixed-step"))
        rows = np.c_[np.arange(10) * 0.1, np.ones(10)]
        samples.append_chunk(session, run.id, 0.0, 0.9, ["time", "x"], rows)
        audit.record(session, "limit-trip", "X1 stroke above 0.9 of its band", user=operator, run=run)
    engine.dispose()


def table_counts(url: str) -> dict[str, int]:
    engine = make_engine(url)
    with engine.connect() as connection:
        names = set(inspect(connection).get_table_names())
        counts = {t: connection.execute(text(f"SELECT count(*) FROM {t}")).scalar()
                  for t in TABLES if t in names}
    engine.dispose()
    return counts


def schema_differences(url: str) -> list:
    engine = make_engine(url)
    with engine.connect() as connection:
        differences = compare_metadata(MigrationContext.configure(connection), Base.metadata)
    engine.dispose()
    return differences


def test_head_schema_matches_the_models(tmp_path):
    url = migrated(tmp_path / "db.sqlite3")
    assert current_revision(url) == "0008"
    assert schema_differences(url) == []
    # The comparison does see a difference: down to 0001, runs.specimen_name, the hybrid, invitation and
    # activity tables, the steps' per-run numbering, the station's boxes and the lab's stations are missing.
    downgrade(url, "0001")
    differences = schema_differences(url)
    assert sorted(d[1].name for d in differences if d[0] == "add_table") == [
        "activities", "hybrid_runs", "hybrid_steps", "invitation_sessions", "invitations"]
    assert sorted((d[2], d[3].name) for d in differences if d[0] == "add_column") == [
        ("control_lease", "station"), ("events", "station"), ("runs", "specimen_name"), ("runs", "station"),
        ("runs", "time_offset_s"), ("sample_chunks", "box"), ("steps", "activity_id"), ("steps", "box"),
        ("steps", "station"), ("steps", "station_step"), ("steps", "worker_step")]
    # steps: one number per run and box, a journal seq per station and box, and its activity; a box's
    # chunks in time; a lease per station
    assert sorted(d[0] for d in differences if d[0] not in ("add_table", "add_index", "add_column")) == [
        "add_constraint", "add_constraint", "add_constraint", "add_fk", "remove_constraint", "remove_index"]


@pytest.mark.sqlite_only
def test_connections_use_wal_and_enforce_foreign_keys(tmp_path):
    url = migrated(tmp_path / "db.sqlite3")
    engine = make_engine(url)
    with engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        with pytest.raises(IntegrityError):
            connection.execute(text("INSERT INTO login_sessions (token_hash, user_id, created_at, expires_at,"
                                    " last_seen) VALUES ('x', 42, '2025-01-01', '2025-01-02', '2025-01-01')"))
        assert (tmp_path / "db.sqlite3-wal").exists()
    engine.dispose()
    # WAL is recorded in the file: header bytes 18-19 (read and write versions) are 2.
    assert (tmp_path / "db.sqlite3").read_bytes()[18:20] == bytes([2, 2])


def test_only_sqlite_and_postgresql_through_psycopg_are_accepted():
    with pytest.raises(ValueError, match="SQLite or PostgreSQL"):
        make_engine("mysql://localhost/lbcb")
    with pytest.raises(ValueError, match="psycopg"):
        make_engine("postgresql+psycopg2://localhost/lbcb")


def test_downgrade_and_upgrade_keep_the_surviving_data(tmp_path):
    url = migrated(tmp_path / "db.sqlite3")
    populate(url)
    before = table_counts(url)
    assert set(before) == set(TABLES) and all(before.values())

    downgrade(url, "0001")
    assert table_counts(url) == before
    engine = make_engine(url)
    with engine.connect() as connection:
        assert "specimen_name" not in {c["name"] for c in inspect(connection).get_columns("runs")}
        notes = connection.execute(text("SELECT specimen_notes FROM runs")).scalar()
        assert notes == "cracks at 2 mm"
    engine.dispose()

    upgrade_to_head(url)
    assert table_counts(url) == before
    session, engine = open_session(url)
    with session:
        run = runs.open_run(session)
        assert run.specimen_name is None and run.specimen_notes == "cracks at 2 mm"
        assert run.configuration == {"box": "uiuc", "gains": [1.0, 2.0]}
        assert steps.list_steps(session, run.id).total == 2
        assert steps.store_journal_entry(session, run.id, journal_entry(3))
    engine.dispose()

    downgrade(url, "base")
    assert current_revision(url) is None
    engine = make_engine(url)
    with engine.connect() as connection:
        assert inspect(connection).get_table_names() == ["alembic_version"]
    engine.dispose()

    upgrade_to_head(url)
    assert table_counts(url) == dict.fromkeys(TABLES, 0)
    assert schema_differences(url) == []
    populate(url)
    assert table_counts(url) == before


def test_migrations_run_from_any_working_directory(tmp_path):
    assert migrations_dir() == REPO / "alembic"
    url = f"sqlite:///{tmp_path / 'elsewhere.sqlite3'}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    code = ("import sys; from backend.db.session import upgrade_to_head, current_revision; "
            "upgrade_to_head(sys.argv[1]); print(current_revision(sys.argv[1]))")
    out = subprocess.run([sys.executable, "-c", code, url], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=60, check=True)
    assert out.stdout.strip() == "0008"
