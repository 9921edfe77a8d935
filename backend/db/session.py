"""Engines, sessions and migrations for the SQLite database.

Every connection is set up by :func:`make_engine` with ``journal_mode=WAL``
(readers never block the writer, and the step journal's writer never waits for
an archive query), ``synchronous=FULL`` (the log is fsynced at every commit:
a step acknowledged to the worker survives a power cut too, at a few ms per
commit — steps come seconds apart, archive chunks once a second) and
``foreign_keys=ON``.

Before anything else starts, :func:`check_database` runs ``PRAGMA quick_check``
on the file and :func:`restrict_database_files` makes it (and its ``-wal`` and
``-shm``, which SQLite creates with the database's own mode) readable by the
owner only: it holds password hashes and session hashes.

The schema is changed only by Alembic (:func:`upgrade_to_head` on start). The
revisions live in the top-level ``alembic/`` folder, found by
:func:`migrations_dir` next to the ``backend`` package (a checkout or an
editable install) or under ``<prefix>/share/lbcb-om/alembic`` (a wheel that
ships it as data files), whatever the working directory.
"""

from __future__ import annotations

import os
import sqlite3
import sys
from pathlib import Path
from urllib.parse import quote

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

# How long a connection waits for another writer's lock before failing, s.
BUSY_TIMEOUT_S = 30.0
POOL_SIZE = 40              # connections kept: one per threadpool thread
POOL_OVERFLOW = 10          # and a few more (the e-stop path's own, the background tasks')


def make_engine(url: str, *, foreign_keys: bool = True) -> Engine:
    """A SQLAlchemy engine for a SQLite database, each connection in WAL mode.

    Parameters
    ----------
    url : str
        ``sqlite:///path/to/file.sqlite3`` (``sqlite://`` for in-memory, where WAL
        does not apply).
    foreign_keys : bool
        Enforce foreign keys (``PRAGMA foreign_keys``). Migrations turn it off:
        SQLite's batch mode recreates tables, and dropping a referenced table
        with enforcement on would delete or refuse the referring rows.

    Raises
    ------
    ValueError
        For a database other than SQLite.
    """
    if make_url(url).get_backend_name() != "sqlite":
        raise ValueError(f"the storage is SQLite; got {make_url(url).get_backend_name()!r}")
    # The API serves requests from a thread pool: connections move between threads. The pool
    # keeps as many connections as that pool has threads (anyio's 40): a connection beyond the
    # kept ones is opened and closed for each use, and each opening sets the pragmas again,
    # which waits on the writers; under a flood of logins that churn halved the answer rate.
    engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": BUSY_TIMEOUT_S},
                           pool_size=POOL_SIZE, max_overflow=POOL_OVERFLOW)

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


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """A session factory; objects stay readable after commit (``expire_on_commit=False``)."""
    return sessionmaker(engine, expire_on_commit=False)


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


def current_revision(url: str) -> str | None:
    """The revision the database is at, None before the first upgrade."""
    engine = make_engine(url)
    try:
        with engine.connect() as connection:
            return MigrationContext.configure(connection).get_current_revision()
    finally:
        engine.dispose()
