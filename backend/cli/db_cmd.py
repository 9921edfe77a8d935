"""``lbcb-om db``: a database's schema, for the lab's admin.

``lbcb-om db upgrade`` migrates a database to this version's schema (a lab's
PostgreSQL: run it once when the lab sets the database up, and after each
update of the software, with no station running on it; a station's SQLite file
is migrated by ``serve`` itself); ``lbcb-om db current`` prints the revision a
database is at and the one this version needs. The database is
``--database-url`` (or ``LBCB_OM_DATABASE``), else the SQLite file in
``--data-dir``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("db", help="migrate or inspect a database's schema",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=("upgrade", "current"))
    parser.add_argument("--database-url", default=None, metavar="URL",
                        help="postgresql+psycopg://role:password@host/database (default: the data folder's "
                             "SQLite file)")
    parser.add_argument("--data-dir", type=Path, default=Path("lbcb-om-data"))
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.set_defaults(run=run)


def run(args) -> int:
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import OperationalError

    from backend.core.config import Settings
    from backend.db.session import current_revision, engine_name, head_revision, upgrade_to_head

    settings = Settings(data_dir=args.data_dir, **({} if args.database_url is None
                                                   else {"database": args.database_url}))
    url = settings.database_url
    engine_name(url)        # ValueError (exit 2) for a database other than SQLite or PostgreSQL
    shown = make_url(url).render_as_string(hide_password=True)
    if settings.uses_sqlite and not settings.database_path.exists() and args.action == "current":
        raise ValueError(f"there is no database at {settings.database_path}")
    if settings.uses_sqlite and args.action == "upgrade":
        settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        before = current_revision(url)
        if args.action == "upgrade":
            upgrade_to_head(url)
        after = current_revision(url)
    except OperationalError as exc:
        print(f"lbcb-om db: the database {shown} cannot be reached: {str(exc.orig or exc).strip()[:300]}",
              file=sys.stderr)
        return 2
    head = head_revision()
    if args.json:
        print(json.dumps({"database": shown, "before": before, "revision": after, "head": head}))
    elif args.action == "upgrade":
        print(f"{shown}: {before or 'empty'} -> {after}" if before != after else f"{shown}: at {after} already")
    else:
        print(f"{shown}: at {after or 'no schema'}; this version needs {head}")
    return 0
