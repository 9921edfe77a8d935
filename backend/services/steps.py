"""Completed steps from the worker's journal: idempotent storage, paging, CSV and JSON export.

A journal entry is ``{"seq", "record", ...}`` (``"time"`` and ``"redelivered"``
may come with it); the record is a step's ``to_dict()`` plus ``"kind"``
(``"step"``, ``"mixed-step"`` or ``"stiffness-probe"``), ``"time"`` (the controller's clock, s),
``"timing"`` and ``"kinematic_jacobian"``. A ramp-hold step's Cartesian command
is its ``target``; a mixed step's is its ``command`` (its ``target`` holds loads
on the load-controlled axes) and it has no actuator-space fields. A stiffness
probe's (``control_worker.control.stiffness_probe``) target and command are the
pose it probed about, its measured pose and loads those after the return there,
and its record keeps the measured K.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.dialects.sqlite import insert
from sqlalchemy.orm import Session

from backend.db.models import STEP_KINDS, Step, User
from backend.services.paging import check_page
from backend.services.runs import get_run

_DOFS = ("Dx", "Dy", "Dz", "Rx", "Ry", "Rz")
_LOADS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
_ACTUATORS = ("X1", "X2", "Y1", "Z1", "Z2", "Z3")
# The original Operation Manager's step file columns.
CSV_COLUMNS = (("Time", "Step", "Substep", "Correction Step")
               + tuple(f"Command {d}" for d in _DOFS) + _DOFS + _LOADS
               + tuple(f"Command {a}" for a in _ACTUATORS) + tuple(f"LVDT {a}" for a in _ACTUATORS)
               + tuple(f"Load Cell {a}" for a in _ACTUATORS))
_EXPORT_BATCH = 500


class InvalidJournalEntry(ValueError):
    """A journal entry without the fields a step needs."""


@dataclass(frozen=True)
class StepPage:
    """One page of a run's steps, in journal order, and how many the run has."""

    items: list[Step]
    total: int


def _step_values(record: dict) -> dict:
    kind = record["kind"]
    if kind not in STEP_KINDS:
        raise InvalidJournalEntry(f"record kind {kind!r}: expected one of {', '.join(STEP_KINDS)}")
    return {
        "step": int(record["step"]), "substep": int(record.get("substep", 0)),
        "iteration": int(record["iterations"]), "kind": kind, "time_s": float(record["time"]),
        "target": list(record["target"]),
        "command": list(record["command"] if kind == "mixed-step" else record["target"]),
        "measured_cartesian": list(record["measured"]), "loads": list(record["loads"]),
        "strokes": record.get("strokes"), "forces": record.get("forces"), "commands": record.get("commands"),
        "jacobian": record.get("kinematic_jacobian"), "converged": bool(record["converged"]),
        "record": record,
    }


def store_journal_entry(session: Session, run_id: int, entry: dict) -> bool:
    """Store one journal entry in ``run_id``; False when its seq is stored already.

    A redelivered entry is thus harmless: acknowledge the seq to the worker
    whichever the answer.

    Raises
    ------
    RunNotFound
    InvalidJournalEntry
    """
    get_run(session, run_id)
    try:
        seq = int(entry["seq"])
        values = _step_values(entry["record"])
    except InvalidJournalEntry:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidJournalEntry(f"bad journal entry: {exc!r}") from exc
    if seq < 1:
        raise InvalidJournalEntry(f"journal seqs start at 1, got {seq}")
    statement = (insert(Step).values(run_id=run_id, journal_seq=seq, **values)
                 .on_conflict_do_nothing(index_elements=["journal_seq"]))
    stored = session.execute(statement).rowcount == 1
    session.commit()
    return stored


def count_steps(session: Session, run_id: int) -> int:
    return session.scalar(select(func.count()).select_from(Step).where(Step.run_id == run_id))


def list_steps(session: Session, run_id: int, offset: int = 0, limit: int = 100) -> StepPage:
    """Steps ``offset`` .. ``offset + limit`` of a run, oldest first."""
    check_page(offset, limit)
    items = session.scalars(select(Step).where(Step.run_id == run_id).order_by(Step.id)
                            .offset(offset).limit(limit))
    return StepPage(items=list(items), total=count_steps(session, run_id))


def _iter_steps(session: Session, run_id: int):
    query = select(Step).where(Step.run_id == run_id).order_by(Step.id)
    return session.scalars(query.execution_options(yield_per=_EXPORT_BATCH))


def _six(values: list | None) -> list:
    return list(values) if values is not None else [""] * 6


def export_csv(session: Session, run_id: int) -> str:
    """A run's steps as CSV with the original's columns (:data:`CSV_COLUMNS`), one row per step.

    The header row names the columns; there is no units row. Units are SI:
    Time in s (controller clock), Dx/Dy/Dz in m, Rx/Ry/Rz in rad, Fx/Fy/Fz in
    N, Mx/My/Mz in N·m about the control point, actuator commands and LVDTs in
    m, load cells in N. Values: Command D*/R* = the Cartesian command (a
    ramp-hold step's target, a mixed step's displacement command), D*/R* = the
    measured pose, F*/M* = the measured loads, Command X1..Z3 = the final
    actuator commands, LVDT = the hold-averaged strokes, Load Cell = the
    hold-averaged forces (actuator columns empty for mixed steps), Correction
    Step = the iterations. Non-finite numbers are written ``nan`` / ``inf``.
    """
    get_run(session, run_id)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for step in _iter_steps(session, run_id):
        writer.writerow([step.time_s, step.step, step.substep, step.iteration, *step.command,
                         *step.measured_cartesian, *step.loads, *_six(step.commands), *_six(step.strokes),
                         *_six(step.forces)])
    return out.getvalue()


def _strict(value):
    """``value`` with NaN and infinities replaced by None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: _strict(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_strict(item) for item in value]
    return value


def export_json(session: Session, run_id: int) -> str:
    """A run and its steps as strict JSON (non-finite numbers become ``null``).

    ``{"run": {"id", "operator", "configuration_id", "configuration",
    "specimen_name", "specimen_notes", "started_at", "stopped_at",
    "exit_status", "reason"}, "steps": [{"seq", "record"}, ...]}``, times ISO 8601
    UTC, step records as journaled (SI units).
    """
    run = get_run(session, run_id)
    operator = session.get(User, run.operator_id)
    document = {
        "run": {"id": run.id, "operator": operator.username, "configuration_id": run.configuration_id,
                "configuration": run.configuration, "specimen_name": run.specimen_name,
                "specimen_notes": run.specimen_notes, "started_at": run.started_at.isoformat(),
                "stopped_at": None if run.stopped_at is None else run.stopped_at.isoformat(),
                "exit_status": run.exit_status, "reason": run.reason},
        "steps": [{"seq": step.journal_seq, "record": step.record} for step in _iter_steps(session, run_id)],
    }
    return json.dumps(_strict(document), allow_nan=False)
