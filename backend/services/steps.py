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

A station's boxes each journal their own steps: an entry is stored for its box
(``box``, "A" for a one-box setup), each box with its own journal seqs and its own
step numbers in the run. A record a box made as part of a station step carries
the station step's number (``"station_step"``), shared by the records of the
boxes of that station step.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass

from sqlalchemy import func, literal, or_, select
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session

from backend.db.models import STEP_KINDS, Activity, SampleChunk, Step, User, check_box
from backend.services.paging import check_page
from backend.services.runs import get_run

# The Cartesian DOFs and loads of the step files, and their SI units.
DOFS = ("Dx", "Dy", "Dz", "Rx", "Ry", "Rz")
LOADS = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")
_ACTUATORS = ("X1", "X2", "Y1", "Z1", "Z2", "Z3")
# INSERT ... ON CONFLICT DO NOTHING, which both databases have, by dialect.
INSERTS = {"sqlite": sqlite.insert, "postgresql": postgresql.insert}
POSE_UNITS = ("m",) * 3 + ("rad",) * 3
LOAD_UNITS = ("N",) * 3 + ("N·m",) * 3


def _with_unit(name: str, unit: str) -> str:
    return f"{name} [{unit}]"


# The original Operation Manager's step file columns, each with its unit in brackets
# (SI; none for the counters), then the worker's own step counter.
CSV_COLUMNS = (("Time [s]", "Step", "Substep", "Correction Step")
               + tuple(_with_unit(f"Command {d}", u) for d, u in zip(DOFS, POSE_UNITS, strict=True))
               + tuple(_with_unit(d, u) for d, u in zip(DOFS, POSE_UNITS, strict=True))
               + tuple(_with_unit(f, u) for f, u in zip(LOADS, LOAD_UNITS, strict=True))
               + tuple(_with_unit(f"Command {a}", "m") for a in _ACTUATORS)
               + tuple(_with_unit(f"LVDT {a}", "m") for a in _ACTUATORS)
               + tuple(_with_unit(f"Load Cell {a}", "N") for a in _ACTUATORS)
               + ("Worker Step",))
# What a station run's steps export adds: the box of each row and its station step.
STATION_CSV_COLUMNS = ("Box", "Station Step")
# The columns of text (a box's letter) among them; every other holds numbers or is empty.
TEXT_COLUMNS = ("Box",)
# The units of a journal record's fields (export.json's "units").
RECORD_UNITS = {"time": "s", "target": list(POSE_UNITS), "command": list(POSE_UNITS),
                "measured": list(POSE_UNITS), "loads": list(LOAD_UNITS), "strokes": ["m"] * 6,
                "target_strokes": ["m"] * 6, "commands": ["m"] * 6, "forces": ["N"] * 6,
                "note": "a mixed step's target holds loads (N, N·m) on its load-controlled axes"}
_EXPORT_BATCH = 500


class InvalidJournalEntry(ValueError):
    """A journal entry without the fields a step needs."""


@dataclass(frozen=True)
class StepPage:
    """One page of a run's steps, in journal order, how many the run has (of the box
    asked, if one was), and the boxes the run holds steps or samples of."""

    items: list[Step]
    total: int
    boxes: list[str]


def _step_values(record: dict) -> dict:
    kind = record["kind"]
    if kind not in STEP_KINDS:
        raise InvalidJournalEntry(f"record kind {kind!r}: expected one of {', '.join(STEP_KINDS)}")
    return {
        "worker_step": int(record["step"]), "substep": int(record.get("substep", 0)),
        "iteration": int(record["iterations"]), "kind": kind, "time_s": float(record["time"]),
        "target": list(record["target"]),
        "command": list(record["command"] if kind == "mixed-step" else record["target"]),
        "measured_cartesian": list(record["measured"]), "loads": list(record["loads"]),
        "strokes": record.get("strokes"), "forces": record.get("forces"), "commands": record.get("commands"),
        "jacobian": record.get("kinematic_jacobian"), "converged": bool(record["converged"]),
        "station_step": _station_step(record), "record": record,
    }


def _station_step(record: dict) -> int | None:
    """The record's station step (a positive integer), None for a step sent to its box alone."""
    number = record.get("station_step")
    if number is None:
        return None
    if isinstance(number, bool) or not isinstance(number, int) or number < 1:
        raise InvalidJournalEntry(f"station_step {number!r}: expected a positive integer")
    return number


def store_journal_entry(session: Session, run_id: int, entry: dict, box: str = "A") -> bool:
    """Store one journal entry of box ``box``'s worker in ``run_id``; False when that box's
    seq is stored already (another box's same seq is another step).

    A redelivered entry is thus harmless: acknowledge the seq to the worker
    whichever the answer.

    Raises
    ------
    RunNotFound
    InvalidJournalEntry
    ValueError
        ``box`` is not a station's box.
    """
    check_box(box)
    run = get_run(session, run_id)
    try:
        seq = int(entry["seq"])
        values = _step_values(entry["record"])
        values["time_s"] += run.time_offset_s          # the run's time axis (0 unless reopened)
    except InvalidJournalEntry:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise InvalidJournalEntry(f"bad journal entry: {exc!r}") from exc
    if seq < 1:
        raise InvalidJournalEntry(f"journal seqs start at 1, got {seq}")
    # The box's next number in the run, in the same statement (the step path has one writer).
    number = (select(func.coalesce(func.max(Step.step), 0) + 1).where(Step.run_id == run_id, Step.box == box)
              .scalar_subquery())
    insert = INSERTS[session.get_bind().dialect.name]
    statement = (insert(Step).values(run_id=run_id, box=box, station=run.station, journal_seq=seq, step=number,
                                     activity_id=_activity_at(session, run_id, values["time_s"]), **values)
                 .on_conflict_do_nothing(index_elements=["station", "box", "journal_seq"]).returning(Step.id))
    stored = session.execute(statement).scalar() is not None
    session.commit()
    return stored


def _activity_at(session: Session, run_id: int, time_s: float) -> int | None:
    """The run's function or playlist whose window holds ``time_s`` (the run's time axis):
    started at or before it, and running still or ended at or after it."""
    return session.scalar(
        select(Activity.id).where(Activity.run_id == run_id, Activity.t_start <= literal(time_s),
                                  or_(Activity.t_end.is_(None), Activity.t_end >= literal(time_s)))
        .order_by(Activity.id.desc()).limit(1))


def _of_run(run_id: int, box: str | None) -> list:
    """The conditions on steps of a run, and of one box if ``box`` is given."""
    return [Step.run_id == run_id] if box is None else [Step.run_id == run_id, Step.box == check_box(box)]


def count_steps(session: Session, run_id: int, box: str | None = None) -> int:
    return session.scalar(select(func.count()).select_from(Step).where(*_of_run(run_id, box)))


def run_boxes(session: Session, run_id: int) -> list[str]:
    """The boxes a run holds steps or samples of, in order ("A" alone for a one-box run's,
    none for a run with neither)."""
    stepped = select(Step.box).where(Step.run_id == run_id).distinct()
    sampled = select(SampleChunk.box).where(SampleChunk.run_id == run_id).distinct()
    return sorted(set(session.scalars(stepped)) | set(session.scalars(sampled)))


def list_steps(session: Session, run_id: int, offset: int = 0, limit: int = 100, box: str | None = None) -> StepPage:
    """Steps ``offset`` .. ``offset + limit`` of a run (of box ``box`` only, if given), oldest first.

    Raises ValueError for a bad page or an unknown box."""
    check_page(offset, limit)
    items = session.scalars(select(Step).where(*_of_run(run_id, box)).order_by(Step.id)
                            .offset(offset).limit(limit))
    return StepPage(items=list(items), total=count_steps(session, run_id, box), boxes=run_boxes(session, run_id))


def _iter_steps(session: Session, run_id: int):
    query = select(Step).where(Step.run_id == run_id).order_by(Step.id)
    return session.scalars(query.execution_options(yield_per=_EXPORT_BATCH))


def is_station_run(session: Session, run_id: int) -> bool:
    """Whether a run's steps are a station's: a box other than A's, or a station step, among them."""
    return session.scalar(select(Step.id).where(Step.run_id == run_id, or_(
        Step.box != "A", Step.station_step.is_not(None))).limit(1)) is not None


def _six(values: list | None) -> list:
    return list(values) if values is not None else [None] * 6


def step_columns(station: bool) -> tuple[str, ...]:
    """The step export's column headers: :data:`CSV_COLUMNS`, and a station run's
    :data:`STATION_CSV_COLUMNS` after them."""
    return CSV_COLUMNS + STATION_CSV_COLUMNS if station else CSV_COLUMNS


def step_rows(session: Session, run_id: int, station: bool) -> Iterator[list]:
    """The run's steps as rows of :func:`step_columns` (numbers, a station step's box a
    letter, None for an empty field), in the order stored, read :data:`_EXPORT_BATCH` at a time."""
    for step in _iter_steps(session, run_id):
        row = [step.time_s, step.step, step.substep, step.iteration, *step.command, *step.measured_cartesian,
               *step.loads, *_six(step.commands), *_six(step.strokes), *_six(step.forces), step.worker_step]
        if station:
            row += [step.box, step.station_step]
        yield row


def export_csv(session: Session, run_id: int) -> str:
    """A run's steps as CSV with the original's columns (:data:`CSV_COLUMNS`), one row per step.

    One header row names the columns, each with its unit in brackets ("Dx [m]",
    "Fx [N]"; no units row). Units are SI: Time in s (the controller's clock, plus
    the run's ``time_offset_s`` once it was reopened after a restart),
    Dx/Dy/Dz in m, Rx/Ry/Rz in rad, Fx/Fy/Fz in N, Mx/My/Mz in N·m about the
    control point, actuator commands and LVDTs in m, load cells in N. Step is
    the run's own step number (1..N), Worker Step the worker's counter (for
    tracing back to its log). Values: Command D*/R* = the Cartesian command (a
    ramp-hold step's target, a mixed step's displacement command), D*/R* = the
    measured pose, F*/M* = the measured loads, Command X1..Z3 = the final
    actuator commands, LVDT = the hold-averaged strokes, Load Cell = the
    hold-averaged forces (actuator columns empty for mixed steps), Correction
    Step = the iterations. Non-finite numbers are written ``nan`` / ``inf``.

    A station run's (:func:`is_station_run`) rows hold every box's steps in the
    order stored, and two more columns (:data:`STATION_CSV_COLUMNS`): Box (A, B or
    C; Step is then the box's own number in the run) and Station Step (the station
    step the row belongs to, shared by its boxes' rows; empty for a step sent to one
    box). A one-box run's columns are the original's, as they always were.
    """
    get_run(session, run_id)
    station = is_station_run(session, run_id)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(step_columns(station))
    writer.writerows(step_rows(session, run_id, station))        # None: an empty field
    return out.getvalue()


def strict_json(value):
    """``value`` with NaN and infinities replaced by None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: strict_json(item) for key, item in value.items()}
    if isinstance(value, list):
        return [strict_json(item) for item in value]
    return value


def export_json(session: Session, run_id: int) -> str:
    """A run and its steps as strict JSON (non-finite numbers become ``null``).

    ``{"run": {"id", "operator", "configuration_id", "configuration",
    "specimen_name", "specimen_notes", "started_at", "stopped_at",
    "exit_status", "reason", "boxes"}, "units": {field: unit(s)}, "steps": [{"box", "seq",
    "step", "worker_step", "station_step", "activity_id", "record"}, ...]}``, times ISO 8601
    UTC, step records as journaled (SI units: ``units`` names them per record field,
    :data:`RECORD_UNITS`), every box's steps in the order stored: ``box`` the box whose
    worker journaled it, ``seq`` its seq in that box's journal, ``step`` the box's own
    number in the run, ``station_step`` the station step it belongs to (null for a step
    sent to one box); ``boxes`` the boxes the run holds steps or samples of.
    """
    run = get_run(session, run_id)
    operator = session.get(User, run.operator_id)
    document = {
        "run": {"id": run.id, "operator": operator.username, "configuration_id": run.configuration_id,
                "configuration": run.configuration, "specimen_name": run.specimen_name,
                "specimen_notes": run.specimen_notes, "started_at": run.started_at.isoformat(),
                "stopped_at": None if run.stopped_at is None else run.stopped_at.isoformat(),
                "exit_status": run.exit_status, "reason": run.reason, "boxes": run_boxes(session, run_id)},
        "units": RECORD_UNITS,
        "steps": [{"box": step.box, "seq": step.journal_seq, "step": step.step, "worker_step": step.worker_step,
                   "station_step": step.station_step, "activity_id": step.activity_id, "record": step.record}
                  for step in _iter_steps(session, run_id)],
    }
    return json.dumps(strict_json(document), allow_nan=False)
