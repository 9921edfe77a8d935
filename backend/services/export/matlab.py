"""A run (or a hybrid run) as a MATLAB v5 MAT-file, its tables streamed through files.

Variables: ``run`` (a struct of :mod:`backend.services.export.metadata`'s fields), one
struct per table (``steps`` and ``samples``; a hybrid run's ``response``) whose fields
are the table's columns as N×1 doubles (a station step's ``Box`` an N×1 char), named
by :func:`backend.services.export.tables.identifier`, and ``units``, a struct of one
struct per table: ``units.steps.Dx`` = 'm'.

Memory stays bounded for any run: one pass over the table's blocks appends each
column to a raw file of its own (float64 or ASCII) in a temporary folder beside the
output, then the file is assembled by :mod:`backend.services.export.mat5`, copying
those files in blocks. A variable over the format's 2 GiB is refused
(:class:`backend.services.export.mat5.MatSizeError`) before the output is written.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from backend.services.export import mat5
from backend.services.export.tables import ExportError, Table


def _value(value: float | str) -> mat5.Array:
    return mat5.text(value) if isinstance(value, str) else mat5.scalar(value)


def _spooled(table: Table, folder: Path) -> tuple[mat5.Struct, int]:
    """``table``'s columns written to raw files in ``folder``: its struct and its rows."""
    paths = [folder / f"{table.name}.{i}" for i in range(len(table.columns))]
    files = [path.open("wb") for path in paths]
    rows = 0
    try:
        for block in table.blocks:
            for column, values, out in zip(table.columns, block, files, strict=True):
                if column.text:
                    data = "".join(values.tolist()).encode("ascii")
                    if len(data) != len(values):
                        raise ExportError(f"{table.name}.{column.label}: expected one ASCII character a row")
                    out.write(data)
                else:
                    out.write(np.ascontiguousarray(values, dtype="<f8").tobytes())
            rows += len(block[0]) if block else 0
    finally:
        for out in files:
            out.close()
    fields = {c.field: (mat5.char_column if c.text else mat5.double_column)(path, rows)
              for c, path in zip(table.columns, paths, strict=True)}
    return mat5.Struct(fields), rows


def write_mat(path: Path, metadata: dict[str, float | str], tables: list[Table], description: str) -> dict[str, int]:
    """Write ``tables`` and ``metadata`` (the ``run`` struct) to the MAT-file ``path``; the
    rows of each table by name.

    Raises
    ------
    MatSizeError
        A table over 2 GiB (nothing is written to ``path``).
    ExportError
    """
    path = Path(path)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".export-") as folder:
        variables: dict[str, mat5.Array | mat5.Struct] = {
            "run": mat5.Struct({name: _value(value) for name, value in metadata.items()})}
        counts, units = {}, {}
        for table in tables:
            variables[table.name], counts[table.name] = _spooled(table, Path(folder))
            units[table.name] = mat5.Struct({c.field: mat5.text(c.unit) for c in table.columns})
        variables["units"] = mat5.Struct(units)
        for name, value in variables.items():
            mat5.check_size(name, value)
        with path.open("wb") as out:
            mat5.write(out, variables, description)
    return counts

