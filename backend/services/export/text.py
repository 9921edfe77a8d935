"""The text exports as files: a run's CSV and JSON (the API's ``export.csv``, ``export.json``),
a hybrid run's response as CSV and its step records as JSON."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from sqlalchemy.orm import Session

from backend.services import hybrid_archive, steps
from backend.services.export.tables import Table


def write_run(session: Session, run_id: int, fmt: str, path: Path) -> int:
    """The run's steps as ``fmt`` ("csv" or "json") to ``path``; how many steps."""
    document = steps.export_csv(session, run_id) if fmt == "csv" else steps.export_json(session, run_id)
    Path(path).write_text(document, encoding="utf-8")
    return steps.count_steps(session, run_id)


def write_table_csv(table: Table, path: Path) -> int:
    """``table`` as CSV, a header row of its columns with their units in brackets ("Time [s]";
    a count bare), NaN an empty field; its rows."""
    rows = 0
    with Path(path).open("w", encoding="utf-8", newline="") as out:
        writer = csv.writer(out, lineterminator="\n")
        writer.writerow([f"{c.label} [{c.unit}]" if c.unit else c.label for c in table.columns])
        for block in table.blocks:
            for row in zip(*(values.tolist() for values in block), strict=True):
                writer.writerow(["" if isinstance(v, float) and math.isnan(v) else v for v in row])
            rows += len(block[0]) if block else 0
    return rows


def write_hybrid_json(session: Session, run_id: int, path: Path) -> int:
    """A hybrid run as strict JSON, ``{"run": ..., "model": ..., "steps": [StepRecord, ...]}``
    (the API's run view, its model document, its committed step records; non-finite numbers
    null); how many steps."""
    run = hybrid_archive.get_run(session, run_id)
    records = hybrid_archive.history(session, run_id)
    document = {"run": hybrid_archive.public(run), "model": run.model, "steps": records}
    Path(path).write_text(json.dumps(steps.strict_json(document), allow_nan=False), encoding="utf-8")
    return len(records)
