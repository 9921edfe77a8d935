"""What an export holds: tables of named columns, read in blocks, and their names as identifiers.

A :class:`Table` is a run's steps, one box's (or the joined boxes') continuous samples, or a
hybrid run's model response: its :class:`Column` s, each with the name the CSV export gives
it (:attr:`Column.label`, without the unit), that name made a valid MATLAB identifier
(:attr:`Column.field`, :func:`identifier`) and its SI unit, and the rows as blocks (one 1-D
array per column and block), read from the database a block at a time so that no table is
ever held whole.

The columns are the CSV exports' own (:data:`backend.services.steps.CSV_COLUMNS`, the
archive's columns and :func:`backend.services.samples.column_unit`), not copies of them.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.models import HybridStep
from backend.services import hybrid_archive, samples, steps

#: MATLAB's longest variable or field name (``namelengthmax``).
MAX_IDENTIFIER_CHARS = 63
STEP_BLOCK_ROWS = 500            # steps converted at a time
HYBRID_BLOCK_ROWS = 1000         # hybrid step records converted at a time
_HEADER = re.compile(r"^(?P<label>.*?) \[(?P<unit>[^\]]*)\]$")
_NOT_WORD = re.compile(r"[^0-9A-Za-z]+")
# A global DOF named like a rotation (its last part rx, ry or rz, or rot..., theta...): rad and
# N·m; any other a translation (m, N). The hybrid page's rule (frontend/js/hybrid/step_channels.js).
_ROTATION_NAME = re.compile(r"(^|[-_.:/\s])(r[xyz]|rot\w*|theta\w*|θ\w*)$", re.IGNORECASE)
# A continuous run's error indicators (backend.hybrid.continuous) and their units.
INDICATOR_UNITS = {"tracking_error_m": "m", "tracking_error_rad": "rad", "load_error_ratio": "",
                   "energy_error_j": "J", "input_energy_j": "J", "energy_error_ratio": ""}


class ExportError(ValueError):
    """A run that cannot be exported in the format asked; the message says why."""


def identifier(label: str) -> str:
    """``label`` as a MATLAB identifier: every run of characters other than ASCII letters
    and digits one underscore, none at the ends, an ``x`` before a leading digit
    ("Command Dx" → ``Command_Dx``, "A.stroke.X1" → ``A_stroke_X1``, "Load Cell Z3" →
    ``Load_Cell_Z3``).

    Raises
    ------
    ExportError
        The identifier would be longer than :data:`MAX_IDENTIFIER_CHARS`.
    """
    name = _NOT_WORD.sub("_", label).strip("_") or "x"
    if name[0].isdigit():
        name = "x" + name
    if len(name) > MAX_IDENTIFIER_CHARS:
        raise ExportError(f"column {label!r}: {name!r} is longer than MATLAB's {MAX_IDENTIFIER_CHARS} characters")
    return name


@dataclass(frozen=True)
class Column:
    """A column: its CSV name without the unit, that name as an identifier, its SI unit
    ("" for a count or a code), and whether it holds one character per row (a station
    step's box) instead of numbers."""

    label: str
    field: str
    unit: str
    text: bool = False


def column(label: str, unit: str, text: bool = False) -> Column:
    return Column(label, identifier(label), unit, text)


def header_column(header: str, text: bool = False) -> Column:
    """The column of a CSV header cell, its unit in brackets ("Dx [m]") or none ("Step")."""
    match = _HEADER.match(header)
    return column(match["label"], match["unit"], text) if match else column(header, "", text)


@dataclass
class Table:
    """A table's columns and its rows as blocks: each block one 1-D array per column (float64,
    or ``"<U1"`` for a text column), in row order. ``blocks`` is read once."""

    name: str
    columns: list[Column]
    blocks: Iterator[list[np.ndarray]]

    def __post_init__(self):
        fields = [c.field for c in self.columns]
        repeated = sorted({f for f in fields if fields.count(f) > 1})
        if repeated:
            raise ExportError(f"{self.name}: columns named alike once made identifiers: {', '.join(repeated)}")


def _numbers(values: list) -> np.ndarray:
    return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)


def _as_columns(rows: list[list], columns: list[Column]) -> list[np.ndarray]:
    by_column = list(zip(*rows, strict=True)) if rows else [()] * len(columns)
    return [np.array(values, dtype="<U1") if c.text else _numbers(list(values))
            for c, values in zip(columns, by_column, strict=True)]


def _batched(rows: Iterator[list], size: int) -> Iterator[list[list]]:
    batch = []
    for row in rows:
        batch.append(row)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def steps_table(session: Session, run_id: int) -> Table:
    """The run's steps as its CSV export has them (:func:`backend.services.steps.export_csv`):
    the same columns (a station run's with Box, a text column, and Station Step) and rows;
    an empty field is NaN."""
    station = steps.is_station_run(session, run_id)
    columns = [header_column(h, text=h in steps.TEXT_COLUMNS) for h in steps.step_columns(station)]
    rows = steps.step_rows(session, run_id, station)
    return Table("steps", columns, (_as_columns(batch, columns) for batch in _batched(rows, STEP_BLOCK_ROWS)))


def samples_table(session: Session, run_id: int, box: str | None = None,
                  on_chunk: Callable[[], None] | None = None, name: str = "samples") -> Table | None:
    """The run's continuous samples as its CSV export has them
    (:func:`backend.services.samples.csv_text` of the whole run, every row): one box's
    (``box``) or, without it, a station run's boxes joined on one time axis with their
    columns prefixed ("A.stroke.X1"); None for a run without samples. ``on_chunk`` is called
    after each stored chunk is read."""
    stream = samples.run_stream(session, run_id, box=box, on_chunk=on_chunk)
    if not stream.columns:
        return None
    columns = [column(c, samples.column_unit(c)) for c in stream.columns]
    return Table(name, columns, ([rows[:, i] for i in range(rows.shape[1])] for rows in stream.blocks))


def _is_rotation(dof: str) -> bool:
    return _ROTATION_NAME.search(dof) is not None


def response_table(session: Session, hybrid_run_id: int) -> Table:
    """A hybrid run's model response, one row per committed step (``StepRecord``): Time,
    Step, then per global DOF its displacement, velocity, acceleration, restoring force and
    target displacement, each ground-motion component's acceleration, each substructure's
    measured displacement and loads at its control point, and a continuous run's error
    indicators (:data:`INDICATOR_UNITS`; a missing one NaN).

    Raises
    ------
    HybridRunNotFound
    """
    run = hybrid_archive.get_run(session, hybrid_run_id)
    model = hybrid_archive.model_of(run)
    dofs = list(run.dofs)
    length = ["rad" if _is_rotation(d) else "m" for d in dofs]
    force = ["N·m" if _is_rotation(d) else "N" for d in dofs]
    per_dof = (("Displacement", "displacement", length), ("Velocity", "velocity", [f"{u}/s" for u in length]),
               ("Acceleration", "acceleration", [f"{u}/s²" for u in length]),
               ("Restoring Force", "restoring_force", force),
               ("Target Displacement", "target_displacement", length))
    components = len(model.ground_motion.components)
    subs = [s.name for s in model.substructures]
    indicators = list(INDICATOR_UNITS) if model.continuous is not None else []
    local = (("Measured", "measured", steps.DOFS, steps.POSE_UNITS), ("Load", "loads", steps.LOADS, steps.LOAD_UNITS))
    columns = ([column("Time", "s"), column("Step", "")]
               + [column(f"{label} {d}", unit) for label, _, units in per_dof
                  for d, unit in zip(dofs, units, strict=True)]
               + [column(f"Ground Acceleration {k + 1}", "m/s²") for k in range(components)]
               + [column(f"{s} {label} {axis}", unit) for s in subs for label, _, axes, units in local
                  for axis, unit in zip(axes, units, strict=True)]
               + [column(f"Indicator {key}", INDICATOR_UNITS[key]) for key in indicators])

    def row(record: dict) -> list:
        values = [record["time_s"], record["index"]]
        for _, key, _ in per_dof:
            values += _padded(record.get(key), len(dofs))
        values += _padded(record.get("ground_acceleration"), components)
        for s in subs:
            part = record.get("substructures", {}).get(s, {})
            for _, key, axes, _ in local:
                values += _padded(part.get(key), len(axes))
        found = record.get("indicators") or {}
        return values + [found.get(key) for key in indicators]

    records = session.scalars(select(HybridStep.record).where(HybridStep.hybrid_run_id == hybrid_run_id)
                              .order_by(HybridStep.index).execution_options(yield_per=HYBRID_BLOCK_ROWS))
    return Table("response", columns,
                 (_as_columns([row(r) for r in batch], columns) for batch in _batched(records, HYBRID_BLOCK_ROWS)))


def _padded(values: list | None, count: int) -> list:
    """``count`` values: ``values`` (None for a missing list, or for the ones it lacks)."""
    values = list(values or [])
    return (values + [None] * count)[:count]
