"""The database the storage and API tests run on.

SQLite, a file per test, by default; with ``LBCB_OM_TEST_DATABASE=postgresql``
(``make test`` runs the storage and API suites so a second time) a new database
per test on a real PostgreSQL server (:mod:`postgres_server`), one server per
test process, started at the first need and stopped at the process's exit.
Tests that check what only the SQLite file has are marked ``sqlite_only`` and
left out of that run. :func:`postgres` is also what the PostgreSQL-only tests
(a lab's shared database) use, in either run.
"""

from __future__ import annotations

import atexit
import os
import shutil
from pathlib import Path

import pytest
from sqlalchemy.engine import make_url

from postgres_server import PostgresServer, postgres_bin

ENGINE = os.environ.get("LBCB_OM_TEST_DATABASE", "sqlite")
if ENGINE not in ("sqlite", "postgresql"):
    raise RuntimeError(f"LBCB_OM_TEST_DATABASE={ENGINE!r}: sqlite or postgresql")

_server: PostgresServer | None = None


def postgres() -> PostgresServer:
    """This process's PostgreSQL server; skips (a failure in CI) where it is not installed."""
    global _server
    if _server is None:
        bin_dir = postgres_bin()
        if bin_dir is None:
            pytest.skip("PostgreSQL is not installed (Debian's postgresql: /usr/lib/postgresql/*/bin/initdb)")
        server = PostgresServer(bin_dir)
        try:
            server.start()
        except BaseException:
            server.stop()
            raise
        atexit.register(server.stop)
        _server = server
    return _server


def fresh_url(path: Path) -> str:
    """The URL of an empty database: a SQLite file at ``path``, or a new PostgreSQL database."""
    if ENGINE == "postgresql":
        return postgres().new_database()
    return f"sqlite:///{path}"


def copy_of(url: str, path: Path) -> str:
    """The URL of a copy of the database at ``url`` (nobody connected to it): a file at
    ``path``, or a new PostgreSQL database made from it as a template."""
    if url.startswith("sqlite:///"):
        shutil.copy(url.removeprefix("sqlite:///"), path)
        return f"sqlite:///{path}"
    return postgres().new_database(template=make_url(url).database)
