"""A run (or a hybrid run) as an HDF5 file (h5py), its tables appended block by block.

Layout: one group per run, ``/run-<id>`` (a hybrid run's ``/hybrid-run-<id>``), the
run's fields (:mod:`backend.services.export.metadata`) as its attributes; in it one
group per table (``steps``, ``samples``, a station run's ``samples/A``, ``samples/B``,
...; a hybrid run's ``response``) holding one 1-D dataset per column, named by
:func:`backend.services.export.tables.identifier`, with attributes ``units`` (SI, ""
for a count or a code) and ``label`` (the CSV export's column name). Numbers are
float64 (as stored: the archive's float32 samples exactly), a station step's ``Box``
one-byte strings. Datasets are chunked (:data:`CHUNK_ROWS`), resizable, byte-shuffled
and gzip-compressed at level 1 (MATLAB's ``h5read`` and every HDF5 build read it,
unlike lzf); rows are buffered up to :data:`WRITE_ROWS` and appended in whole chunks, so
memory stays bounded for any run. HDF5's chunk cache is off: every chunk is written once,
whole (but a table's last), and the cache grew the process by ~260 MB over an hour's
archive (3.6 M rows of 32 columns) for nothing.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from backend.services.export.tables import Table

CHUNK_ROWS = 16384          # an HDF5 chunk: 128 KiB of float64
WRITE_ROWS = 32768          # rows buffered per column before they are appended
GZIP_LEVEL = 1


class _Appender:
    """A table's group: one resizable dataset per column, appended in blocks."""

    def __init__(self, group: h5py.Group, table: Table):
        self.datasets = []
        for c in table.columns:
            dataset = group.create_dataset(c.field, shape=(0,), maxshape=(None,), chunks=(CHUNK_ROWS,),
                                           dtype="S1" if c.text else "<f8", compression="gzip",
                                           compression_opts=GZIP_LEVEL, shuffle=True)
            dataset.attrs["units"] = c.unit
            dataset.attrs["label"] = c.label
            self.datasets.append(dataset)
        self.pending: list[list[np.ndarray]] = []
        self.pending_rows = 0
        self.rows = 0

    def add(self, block: list[np.ndarray]) -> None:
        self.pending.append(block)
        self.pending_rows += len(block[0]) if block else 0
        if self.pending_rows >= WRITE_ROWS:
            self.flush(whole_chunks=True)

    def flush(self, whole_chunks: bool = False) -> None:
        """Append the pending rows (``whole_chunks``: as many as fill whole HDF5 chunks,
        the rest kept pending, so that no chunk is written twice)."""
        count = self.pending_rows // CHUNK_ROWS * CHUNK_ROWS if whole_chunks else self.pending_rows
        if count == 0:
            return
        start, end = self.rows, self.rows + count
        kept = []
        for i, dataset in enumerate(self.datasets):
            values = np.concatenate([block[i] for block in self.pending])
            kept.append(values[count:])
            dataset.resize((end,))
            written = values[:count]
            dataset[start:end] = np.char.encode(written, "ascii") if dataset.dtype.kind == "S" else written
        self.rows, self.pending_rows = end, self.pending_rows - count
        self.pending = [kept] if self.pending_rows else []


def write_table(parent: h5py.Group, path: str, table: Table) -> int:
    """``table`` as the group ``path`` under ``parent``; its rows."""
    appender = _Appender(parent.create_group(path), table)
    for block in table.blocks:
        appender.add(block)
    appender.flush()
    return appender.rows


def write_h5(path: Path, group: str, metadata: dict[str, float | str],
             tables: list[tuple[str, Table]]) -> dict[str, int]:
    """Write ``tables`` (group path under ``group`` → table) and ``metadata`` (``group``'s
    attributes) to the HDF5 file ``path``; the rows of each table by its path."""
    with h5py.File(path, "w", rdcc_nbytes=0) as out:
        run = out.create_group(group)
        for name, value in metadata.items():
            run.attrs[name] = value
        return {name: write_table(run, name, table) for name, table in tables}
