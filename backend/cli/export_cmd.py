"""``lbcb-om export``: a run, or a hybrid run, to a file: CSV, JSON, MATLAB (.mat) or HDF5 (.h5).

The database is ``--database-url`` (or ``LBCB_OM_DATABASE``), else the SQLite file
in ``--data-dir``; it is only read (never migrated: a database whose schema is not
this version's is refused, ``lbcb-om db upgrade`` migrates it). A run's CSV and
JSON are its steps, as the archive page's downloads; its ``.mat`` and ``.h5`` hold
its steps and every continuous sample; a hybrid run's (``--hybrid``) hold its model
response. The file (default ``run-<id>.<format>``, ``hybrid-run-<id>.<format>``, in
the working directory) is written under a temporary name beside it and renamed once
complete: an existing file is kept unless ``--force``, and a failure or Ctrl-C
(exit 130) leaves nothing behind. On a terminal a bar shows the chunks read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from backend.cli.progress import progress_bar
from backend.services.export import FORMATS

INTERRUPTED = 130


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("export", help="export a run or a hybrid run to a file (csv, json, mat, h5)",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_id", type=int, metavar="RUN", help="the run's id (a hybrid run's with --hybrid)")
    parser.add_argument("--format", required=True, choices=FORMATS, help="the file's format")
    parser.add_argument("--out", type=Path, default=None, metavar="FILE",
                        help="the file to write (default: run-<id>.<format> in the working directory)")
    parser.add_argument("--hybrid", action="store_true", help="RUN is a hybrid run: export its model response")
    parser.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    parser.add_argument("--data-dir", type=Path, default=Path("lbcb-om-data"))
    parser.add_argument("--database-url", default=None, metavar="URL",
                        help="postgresql+psycopg://role:password@host/database (default: the data folder's "
                             "SQLite file)")
    parser.add_argument("--json", action="store_true", help="print one JSON document (path, bytes, steps, "
                                                            "samples, seconds)")
    parser.set_defaults(run=run)


def _fail(message: str) -> int:
    print(f"lbcb-om export: error: {message}", file=sys.stderr)
    return 2


def _database_url(args) -> str:
    """The database's URL, checked readable and at this version's schema (ValueError otherwise)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import OperationalError

    from backend.core.config import Settings
    from backend.db.session import current_revision, engine_name, head_revision

    settings = Settings(data_dir=args.data_dir, **({} if args.database_url is None
                                                   else {"database": args.database_url}))
    url = settings.database_url
    engine_name(url)
    shown = make_url(url).render_as_string(hide_password=True)
    if settings.uses_sqlite and not settings.database_path.is_file():
        raise ValueError(f"there is no database at {settings.database_path}")
    try:
        revision = current_revision(url)
    except OperationalError as exc:
        raise ValueError(f"the database {shown} cannot be reached: {str(exc.orig or exc).strip()[:300]}") from None
    if revision != head_revision():
        raise ValueError(f"the database {shown} is at schema {revision or 'none'}, this version reads "
                         f"{head_revision()} (lbcb-om db upgrade migrates it)")
    return url


def run(args) -> int:
    from backend.db.session import make_engine, make_sessionmaker
    from backend.services import export
    from backend.services.hybrid_archive import HybridRunNotFound
    from backend.services.runs import RunNotFound

    try:
        url = _database_url(args)
    except ValueError as exc:
        return _fail(str(exc))
    out = args.out if args.out is not None else Path.cwd() / export.file_name(args.run_id, args.format, args.hybrid)
    if out.exists() and not args.force:
        return _fail(f"{out} exists (--force overwrites it)")
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            total = export.blocks_to_read(session, args.run_id, args.format, args.hybrid)
            with progress_bar(f"export {out.name}", total=total or None, quiet=args.json) as bar:
                summary = export.export_file(session, args.run_id, args.format, out, hybrid=args.hybrid,
                                             overwrite=args.force, on_chunk=bar.advance)
    except KeyboardInterrupt:
        print(f"lbcb-om export: interrupted; {out} was not written", file=sys.stderr)
        return INTERRUPTED
    except (RunNotFound, HybridRunNotFound, export.ExportError, export.MatSizeError) as exc:
        return _fail(str(exc))
    except OSError as exc:
        return _fail(f"cannot write {out}: {exc.strerror or exc}")
    finally:
        engine.dispose()
    figures = {"path": str(summary.path.resolve()), "bytes": summary.bytes, "steps": summary.steps,
               "samples": summary.samples, "seconds": round(summary.seconds, 3)}
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"{figures['path']}: {summary.bytes} B, {summary.steps} steps, {summary.samples} samples "
              f"in {summary.seconds:.1f} s")
    return 0

