"""A run's exports to files: CSV, JSON, MATLAB (.mat, v5) and HDF5 (.h5), of a run or a hybrid run.

A run's export holds its steps (:func:`backend.services.steps.export_csv`'s columns and
rows) and, in ``.mat`` and ``.h5``, every sample of its continuous archive; a hybrid
run's holds its model response (:func:`backend.services.export.tables.response_table`).
``.mat`` is written by :mod:`~backend.services.export.matlab`, ``.h5`` by
:mod:`~backend.services.export.hdf5`, CSV and JSON by :mod:`~backend.services.export.text`
(a run's are the API's ``export.csv`` and ``export.json``). Every format reads the
database a block at a time: memory stays bounded for any run.

:func:`export_file` writes to a temporary name in the output's folder and renames it
into place once complete: an interrupted or failed export (Ctrl-C included) leaves no
partial file behind.
"""

from __future__ import annotations

import contextlib
import math
import os
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session

from backend.services import hybrid_archive, runs, samples, steps
from backend.services.export import hdf5, matlab, text
from backend.services.export.mat5 import MatSizeError
from backend.services.export.metadata import hybrid_metadata, run_metadata
from backend.services.export.tables import (HYBRID_BLOCK_ROWS, ExportError, response_table, samples_table,
                                            steps_table)

FORMATS = ("csv", "json", "mat", "h5")
MEDIA_TYPES = {"csv": "text/csv", "json": "application/json", "mat": "application/x-matlab-data",
               "h5": "application/x-hdf5"}

__all__ = ["FORMATS", "MEDIA_TYPES", "ExportError", "ExportSummary", "MatSizeError", "blocks_to_read",
           "export_file", "file_name"]


@dataclass(frozen=True)
class ExportSummary:
    """What an export wrote: the file, its size (B), the steps (a hybrid run's committed
    steps) and the sample rows in it (0 in CSV and JSON, which hold steps only), and how
    long it took (s)."""

    path: Path
    bytes: int
    steps: int
    samples: int
    seconds: float


def file_name(run_id: int, fmt: str, hybrid: bool = False) -> str:
    """The export's default file name: ``run-<id>.<fmt>``, ``hybrid-run-<id>.<fmt>``."""
    return f"{'hybrid-' if hybrid else ''}run-{run_id}.{fmt}"


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: use one of {', '.join(FORMATS)}")


def blocks_to_read(session: Session, run_id: int, fmt: str, hybrid: bool = False) -> int:
    """How many times ``on_chunk`` of :func:`export_file` will be called: the run's stored
    sample chunks (``mat``, ``h5``), a hybrid run's blocks of step records (``csv``, ``mat``,
    ``h5``), 0 for JSON and a run's CSV."""
    if hybrid:
        steps_taken = hybrid_archive.get_run(session, run_id).step
        return 0 if fmt == "json" else math.ceil(steps_taken / HYBRID_BLOCK_ROWS)
    return samples.count_chunks(session, run_id) if fmt in ("mat", "h5") else 0


def _counted(blocks, on_chunk: Callable[[], None] | None):
    for block in blocks:
        if on_chunk is not None:
            on_chunk()
        yield block


def _write_run(session: Session, run_id: int, fmt: str, path: Path, on_chunk) -> tuple[int, int]:
    """Run ``run_id`` as ``fmt`` to ``path``: its steps and sample rows."""
    if fmt in ("csv", "json"):
        return text.write_run(session, run_id, fmt, path), 0
    metadata = run_metadata(session, run_id)
    if fmt == "mat":
        tables = [steps_table(session, run_id), samples_table(session, run_id, on_chunk=on_chunk)]
        counts = matlab.write_mat(path, metadata, [t for t in tables if t is not None],
                                  f"LBCB Operation Manager run {run_id}")
        return counts["steps"], counts.get("samples", 0)
    boxes = samples.sampled_boxes(session, run_id)
    station = steps.run_boxes(session, run_id) not in ([], ["A"])
    tables = [("steps", steps_table(session, run_id))]
    for box in boxes:
        table = samples_table(session, run_id, box=box, on_chunk=on_chunk)
        tables.append((f"samples/{box}" if station else "samples", table))
    counts = hdf5.write_h5(path, f"run-{run_id}", metadata, tables)
    return counts["steps"], sum(rows for name, rows in counts.items() if name.startswith("samples"))


def _write_hybrid(session: Session, run_id: int, fmt: str, path: Path, on_chunk) -> int:
    """Hybrid run ``run_id`` as ``fmt`` to ``path``: its steps."""
    if fmt == "json":
        return text.write_hybrid_json(session, run_id, path)
    table = response_table(session, run_id)
    table.blocks = _counted(table.blocks, on_chunk)
    if fmt == "csv":
        return text.write_table_csv(table, path)
    metadata = hybrid_metadata(session, run_id)
    if fmt == "mat":
        return matlab.write_mat(path, metadata, [table], f"LBCB Operation Manager hybrid run {run_id}")["response"]
    return hdf5.write_h5(path, f"hybrid-run-{run_id}", metadata, [("response", table)])["response"]


def export_file(session: Session, run_id: int, fmt: str, path: Path, *, hybrid: bool = False,
                overwrite: bool = False, on_chunk: Callable[[], None] | None = None) -> ExportSummary:
    """Write run ``run_id`` (a hybrid run's, ``hybrid``) as ``fmt`` (:data:`FORMATS`) to ``path``.

    The file is written under a temporary name in ``path``'s folder and renamed to
    ``path`` once complete; on any failure, or an interrupt, the temporary file is
    removed and ``path`` left as it was. ``on_chunk`` is called after each block read
    (:func:`blocks_to_read` says how many).

    Raises
    ------
    RunNotFound, HybridRunNotFound
        Checked before anything is written.
    ExportError
        An unknown format, ``path`` exists and not ``overwrite``, its folder missing.
    MatSizeError
        A ``.mat`` variable over the format's 2 GiB.
    OSError
        The folder cannot be written.
    """
    check_format(fmt)
    (hybrid_archive.get_run if hybrid else runs.get_run)(session, run_id)
    path = Path(path)
    if path.exists() and not overwrite:
        raise ExportError(f"{path} exists: not overwritten")
    if not path.parent.is_dir():
        raise ExportError(f"{path.parent} is not a folder")
    started = time.perf_counter()
    partial = path.with_name(f".{path.name}.{secrets.token_hex(4)}.partial")
    try:
        if hybrid:
            counts = _write_hybrid(session, run_id, fmt, partial, on_chunk), 0
        else:
            counts = _write_run(session, run_id, fmt, partial, on_chunk)
        os.replace(partial, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            partial.unlink()
        raise
    return ExportSummary(path, path.stat().st_size, *counts, seconds=time.perf_counter() - started)
