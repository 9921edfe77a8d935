"""Engines, sessions and migrations: SQLite in the data folder, or a lab's PostgreSQL.

Every SQLite connection is set up by :func:`make_engine` with ``journal_mode=WAL``
(readers never block the writer, and the step journal's writer never waits for
an archive query), ``synchronous=FULL`` (the log is fsynced at every commit:
a step acknowledged to the worker survives a power cut too, at a few ms per
commit — steps come seconds apart, archive chunks once a second) and
``foreign_keys=ON``.

Before anything else starts, :func:`check_database` runs ``PRAGMA quick_check``
on the file and :func:`restrict_database_files` makes it (and its ``-wal`` and
``-shm``, which SQLite creates with the database's own mode) readable by the
owner only: it holds password hashes and session hashes.

A lab's shared PostgreSQL database (``postgresql+psycopg://``) has none of
that: :func:`check_postgres` checks instead that it is reachable and at this
version's schema, and a station never migrates it (``lbcb-om db upgrade`` does,
run by the lab's admin). Each server's sessions carry its station's name
(:func:`station_of`).

The schema is changed only by Alembic (:func:`upgrade_to_head` on a SQLite
file's start; ``lbcb-om db upgrade`` for PostgreSQL). The
revisions live in the top-level ``alembic/`` folder, found by
:func:`migrations_dir` next to the ``backend`` package (a checkout or an
editable install) or under ``<prefix>/share/lbcb-om/alembic`` (a wheel that
ships it as data files), whatever the working directory.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import sys
from pathlib import Path
from urllib.parse import quote

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError
from sqlalchemy.orm import Session, sessionmaker

from backend.db.models import LONE_STATION

# How long a connection waits for another writer's lock before failing, s.
BUSY_TIMEOUT_S = 30.0
POOL_SIZE = 40              # connections kept: one per threadpool thread
POOL_OVERFLOW = 10          # and a few more (the e-stop path's own, the background tasks')
CONNECT_TIMEOUT_S = 10      # a PostgreSQL server that does not answer in this long is unreachable


#: The databases the storage runs on (SQLAlchemy backend names).
ENGINES = ("sqlite", "postgresql")


def engine_name(url: str) -> str:
    """``"sqlite"`` or ``"postgresql"`` for ``url``.

    Raises
    ------
    ValueError
        For another database, or a PostgreSQL URL with a driver other than psycopg 3.
    """
    parsed = make_url(url)
    name = parsed.get_backend_name()
    if name not in ENGINES:
        raise ValueError(f"the database is SQLite or PostgreSQL; {name!r} is neither")
    if name == "postgresql" and parsed.get_driver_name() != "psycopg":
        raise ValueError(f"a PostgreSQL URL names the psycopg driver (postgresql+psycopg://...), "
                         f"not {parsed.get_driver_name()!r}")
    return name


#: How a float JSON has no word for is stored: ``{"__float__": "NaN"}`` (or
#: ``"Infinity"``, ``"-Infinity"``). PostgreSQL refuses JSON's non-standard ``NaN``;
#: SQLite took it. Both now store strict JSON and give back the same float.
NON_FINITE_KEY = "__float__"
_NON_FINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _strict(value):
    """``value`` with every non-finite float replaced by its :data:`NON_FINITE_KEY` object."""
    if isinstance(value, float) and not math.isfinite(value):
        return {NON_FINITE_KEY: "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")}
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(item) for item in value]
    return value


def dump_json(value) -> str:
    """A JSON column's value as stored: strict JSON on every database."""
    return json.dumps(_strict(value), allow_nan=False)


def _restore(mapping: dict):
    if len(mapping) == 1 and mapping.get(NON_FINITE_KEY) in _NON_FINITE:
        return _NON_FINITE[mapping[NON_FINITE_KEY]]
    return mapping


def load_json(text: str | bytes):
    """A stored JSON column's value, its non-finite floats restored (and a bare ``NaN``,
    as older SQLite rows hold it, read as it was)."""
    return json.loads(text, object_hook=_restore)


def make_engine(url: str, *, foreign_keys: bool = True) -> Engine:
    """A SQLAlchemy engine for the SQLite file or the PostgreSQL database at ``url``.

    Parameters
    ----------
    url : str
        ``sqlite:///path/to/file.sqlite3`` (``sqlite://`` for in-memory, where WAL
        does not apply; each connection in WAL mode otherwise), or
        ``postgresql+psycopg://user:password@host:port/database``.
    foreign_keys : bool
        Enforce foreign keys on SQLite (``PRAGMA foreign_keys``; PostgreSQL
        always does). Migrations turn it off: SQLite's batch mode recreates
        tables, and dropping a referenced table with enforcement on would delete
        or refuse the referring rows.

    Raises
    ------
    ValueError
        For a database other than SQLite or PostgreSQL through psycopg.
    """
    # The API serves requests from a thread pool: connections move between threads. The pool
    # keeps as many connections as that pool has threads (anyio's 40): a connection beyond the
    # kept ones is opened and closed for each use, and each opening sets the pragmas again,
    # which waits on the writers; under a flood of logins that churn halved the answer rate.
    if engine_name(url) == "postgresql":
        # A connection the server dropped (a restart, an idle timeout) is found before use.
        return create_engine(url, pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW, pool_pre_ping=True,
                             connect_args={"connect_timeout": CONNECT_TIMEOUT_S},
                             json_serializer=dump_json, json_deserializer=load_json)
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": BUSY_TIMEOUT_S},
                           pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW,
                           json_serializer=dump_json, json_deserializer=load_json)

    @event.listens_for(engine, "connect")
    def _set_pragmas(dbapi_connection, connection_record) -> None:
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA synchronous=FULL")
        cursor.execute(f"PRAGMA foreign_keys={'ON' if foreign_keys else 'OFF'}")
        cursor.close()

    return engine


DATABASE_FILE_MODE = 0o600
_SIDE_FILES = ("-wal", "-shm", "-journal")


class DatabaseDamaged(RuntimeError):
    """The database file fails SQLite's consistency check; the message says what to do."""


def check_database(path: Path) -> None:
    """Run ``PRAGMA quick_check`` on an existing database file (a missing file passes).

    It reads every page: on a large database it takes a moment.

    Raises
    ------
    DatabaseDamaged
        When SQLite cannot open the file as a database or finds it inconsistent.
    """
    path = Path(path)
    if not path.exists():
        return
    try:
        connection = sqlite3.connect(f"file:{quote(str(path))}?mode=rw", uri=True, timeout=BUSY_TIMEOUT_S)
        try:
            problems = [row[0] for row in connection.execute("PRAGMA quick_check(10)")]
        finally:
            connection.close()
    except sqlite3.DatabaseError as exc:
        problems = [str(exc)]
    if problems != ["ok"]:
        raise DatabaseDamaged(
            f"the database {path} is damaged ({'; '.join(problems)[:500]}). Nothing was started. "
            f"Restore it from a backup, or move it aside (with any {path.name}-wal and {path.name}-shm "
            f"next to it) to start with an empty database, then start again.")


def restrict_database_files(path: Path) -> None:
    """Create the database file if missing, and give it and its side files mode 0600."""
    path = Path(path)
    if not path.exists():
        os.close(os.open(path, os.O_CREAT | os.O_WRONLY, DATABASE_FILE_MODE))
    for candidate in (path, *(path.with_name(path.name + suffix) for suffix in _SIDE_FILES)):
        if candidate.exists():
            os.chmod(candidate, DATABASE_FILE_MODE)


def make_sessionmaker(engine: Engine, station: str = LONE_STATION) -> sessionmaker[Session]:
    """A session factory for ``station`` (the server's name in a shared database: see
    :func:`station_of`); objects stay readable after commit (``expire_on_commit=False``)."""
    return sessionmaker(engine, expire_on_commit=False, info={"station": station})


def station_of(session: Session) -> str:
    """The station a session reads and writes for: the services scope what a station owns
    (its open run and activity, its hybrid runs, its control lease, its events and
    invitations) by it; the archive reads every station's runs."""
    return session.info.get("station", LONE_STATION)


def migrations_dir() -> Path:
    """The Alembic script directory (``alembic/``), wherever the package is.

    Raises
    ------
    FileNotFoundError
        When neither the source tree nor the installed data files hold it.
    """
    here = Path(__file__).resolve()
    candidates = (here.parents[2] / "alembic", Path(sys.prefix) / "share" / "lbcb-om" / "alembic")
    for candidate in candidates:
        # Not the alembic library itself, which is a site-packages neighbour of an installed backend.
        if (candidate / "env.py").is_file() and not (candidate / "__init__.py").exists():
            return candidate
    raise FileNotFoundError("no Alembic migrations in " + " or ".join(str(c) for c in candidates))


def alembic_config(url: str) -> Config:
    """An Alembic configuration for ``url``, independent of the working directory.

    ``alembic/env.py`` reads the URL from ``config.attributes["url"]``. No ini
    file is read, so the application's logging set-up is left alone.
    """
    config = Config()
    config.set_main_option("script_location", str(migrations_dir()))
    config.attributes["url"] = url
    return config


def upgrade_to_head(url: str) -> None:
    """Apply every migration not yet applied (a new file gets the whole schema)."""
    command.upgrade(alembic_config(url), "head")


def downgrade(url: str, revision: str) -> None:
    """Revert migrations down to ``revision`` (``"base"`` drops every table)."""
    command.downgrade(alembic_config(url), revision)


class DatabaseNotReady(RuntimeError):
    """A PostgreSQL database that cannot be used as it is; the message says what to do."""


def head_revision() -> str:
    """The newest migration's revision (what this version of the software needs)."""
    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def check_postgres(url: str) -> None:
    """A lab's PostgreSQL database, checked before a station starts on it: reachable, and
    migrated to exactly this version's head (a station never migrates a shared database:
    the lab's admin does, once, with ``lbcb-om db upgrade``, while no station runs).

    Raises
    ------
    DatabaseNotReady
        Unreachable (the server down, a wrong host, port, role or password), not
        migrated, or migrated past what this version knows.
    """
    shown = make_url(url).render_as_string(hide_password=True)
    try:
        revision = current_revision(url)
    except OperationalError as exc:
        first = str(exc.orig or exc).strip().splitlines()[0] if str(exc.orig or exc).strip() else repr(exc)
        raise DatabaseNotReady(f"the database {shown} cannot be reached: {first}. Nothing was started. "
                               "Check that the server runs and that the URL's host, port, role and "
                               "password are right (docs/deployment.md, 'A lab's database').") from None
    head = head_revision()
    if revision == head:
        return
    if revision is None:
        raise DatabaseNotReady(f"the database {shown} has no schema yet. Nothing was started. Create it once, "
                               f"with no station running: lbcb-om db upgrade --database-url '{shown}'")
    known = {script.revision for script in ScriptDirectory.from_config(alembic_config(url)).walk_revisions()}
    if revision not in known:
        raise DatabaseNotReady(f"the database {shown} is at revision {revision}, newer than this version of "
                               f"lbcb-om knows (head {head}). Nothing was started. Update this station's "
                               "software to the lab's version.")
    raise DatabaseNotReady(f"the database {shown} is at revision {revision}; this version needs {head}. "
                           "Nothing was started. Stop every station on it, then migrate it once: "
                           f"lbcb-om db upgrade --database-url '{shown}'")


def current_revision(url: str) -> str | None:
    """The revision the database is at, None before the first upgrade."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()
