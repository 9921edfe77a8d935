"""What an export says of its run: the fields of a run or a hybrid run, as numbers and text."""

from __future__ import annotations

import json
from datetime import datetime

from sqlalchemy.orm import Session

from backend.db.models import User
from backend.services import hybrid_archive, runs, steps


def _iso(value: datetime | None) -> str:
    return "" if value is None else value.isoformat()


def run_metadata(session: Session, run_id: int) -> dict[str, float | str]:
    """A run's fields: ``id``, ``operator``, ``specimen_name``, ``specimen_notes``,
    ``started_at`` and ``stopped_at`` (ISO 8601 UTC, "" while open), ``exit_status``,
    ``reason``, ``boxes`` ("A,B"), ``time_offset_s``, ``station`` (the station that ran it),
    ``configuration_id`` (NaN for none) and ``configuration`` (the snapshot as JSON text);
    "" for a field that is empty.

    Raises
    ------
    RunNotFound
    """
    run = runs.get_run(session, run_id)
    operator = session.get(User, run.operator_id)
    return {
        "id": run.id, "operator": operator.username if operator else "", "specimen_name": run.specimen_name or "",
        "specimen_notes": run.specimen_notes or "", "started_at": _iso(run.started_at),
        "stopped_at": _iso(run.stopped_at), "exit_status": run.exit_status or "", "reason": run.reason or "",
        "boxes": ",".join(steps.run_boxes(session, run_id)), "time_offset_s": run.time_offset_s,
        "station": run.station,
        "configuration_id": float("nan") if run.configuration_id is None else run.configuration_id,
        "configuration": json.dumps(run.configuration, sort_keys=True),
    }


def hybrid_metadata(session: Session, hybrid_run_id: int) -> dict[str, float | str]:
    """A hybrid run's fields: ``id``, ``name``, ``status``, ``steps`` (committed), ``total_steps``,
    ``dt_s``, ``dofs`` ("x1,x2"), ``run_id`` (the test run it stepped in, NaN for none),
    ``created_at``, ``started_at``, ``ended_at``, ``error``, ``station`` and ``model`` (the
    model document as run, JSON text).

    Raises
    ------
    HybridRunNotFound
    """
    run = hybrid_archive.get_run(session, hybrid_run_id)
    return {
        "id": run.id, "name": run.name, "status": run.status, "steps": run.step, "total_steps": run.total_steps,
        "dt_s": run.dt_s, "dofs": ",".join(run.dofs), "run_id": float("nan") if run.run_id is None else run.run_id,
        "created_at": _iso(run.created_at), "started_at": _iso(run.started_at), "ended_at": _iso(run.ended_at),
        "error": run.error or "", "station": run.station, "model": json.dumps(run.model, sort_keys=True),
    }
