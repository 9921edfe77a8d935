"""Alembic environment: migrate the SQLite database at a URL given by the caller.

The URL comes from, in order: ``config.attributes["url"]`` (set by
:func:`backend.db.session.alembic_config`, the application's way in), the
command line's ``-x url=sqlite:///path``, or ``sqlalchemy.url`` in
``alembic.ini``. Migrations run with foreign keys off and in batch mode
(``render_as_batch``), as SQLite alters most things by recreating the table.
"""

from __future__ import annotations

from logging.config import fileConfig

from alembic import context

from backend.db.models import Base
from backend.db.session import make_engine

config = context.config
if config.config_file_name is not None:
    fileConfig(config.config_file_name)

target_metadata = Base.metadata


def _url() -> str:
    url = (config.attributes.get("url") or context.get_x_argument(as_dictionary=True).get("url")
           or config.get_main_option("sqlalchemy.url"))
    if not url:
        raise RuntimeError("no database URL: pass -x url=sqlite:///path/to/db.sqlite3")
    return url


def run_migrations_offline() -> None:
    """Write the SQL to stdout instead of running it (``alembic upgrade --sql``)."""
    context.configure(url=_url(), target_metadata=target_metadata, literal_binds=True,
                      render_as_batch=True, dialect_opts={"paramstyle": "named"})
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(_url(), foreign_keys=False)
    try:
        with engine.connect() as connection:
            context.configure(connection=connection, target_metadata=target_metadata,
                              render_as_batch=True)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
