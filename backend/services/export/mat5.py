"""A MATLAB level-5 MAT-file writer that streams its arrays from files.

The format (MathWorks, "MAT-File Format", level 5): a 128-byte header (text,
subsystem offset, version 0x0100, endian indicator "IM" for little-endian), then
one data element per variable. A data element is an 8-byte tag (its type and byte
count, uint32 each) and its data, padded to 8 bytes; a variable is an
``miMATRIX`` element holding sub-elements: array flags (class), dimensions, name,
then a numeric or char array's data, or a struct's field-name length, field names
and one ``miMATRIX`` per field (with an empty name).

Every size is known before a byte is written (an :class:`Array` knows its
length), so the file is written front to back in one pass and an array's data is
copied from its file in blocks: nothing the size of the data is ever in memory.
Double arrays are ``miDOUBLE``, char arrays ``miUTF8`` (their dimensions count
characters, as scipy.io.savemat writes them: read as text by MATLAB and scipy alike;
``miUINT16`` would need scipy's ``uint16_codec`` for anything but ASCII). Nothing is
compressed (v5 without the v7 zlib elements), so a variable's element must stay under
:data:`MAX_ELEMENT_BYTES` (2 GiB).
"""

from __future__ import annotations

import shutil
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

MI_INT8, MI_INT32, MI_UINT32, MI_DOUBLE, MI_MATRIX, MI_UTF8 = 1, 5, 6, 9, 14, 16
MX_STRUCT, MX_CHAR, MX_DOUBLE = 2, 4, 6
#: The largest element the format's readers take (its byte count is read as a signed 32-bit number).
MAX_ELEMENT_BYTES = 2**31 - 1
HEADER_TEXT_BYTES = 116
COPY_BLOCK_BYTES = 4 << 20        # copied from an array's file at a time
_MAX_FIELD_NAME_BYTES = 64         # a field name (at most 63 characters) and its terminating NUL


class MatSizeError(ValueError):
    """A variable larger than a v5 MAT-file can hold."""


def _padded(nbytes: int) -> int:
    return (nbytes + 7) // 8 * 8


def _element_size(nbytes: int) -> int:
    """A data element's bytes: the tag and its data padded to 8."""
    return 8 + _padded(nbytes)


@dataclass(frozen=True)
class Array:
    """A 2-D double or char array whose data (column-major: little-endian float64, or UTF-8),
    ``nbytes`` long, is ``data`` (bytes) or the file at ``path``."""

    mx_class: int
    data_type: int
    dims: tuple[int, int]
    nbytes: int
    data: bytes | None = None
    path: Path | None = None


@dataclass(frozen=True)
class Struct:
    """A 1×1 struct: field name → :class:`Array` or :class:`Struct`, in order."""

    fields: dict[str, Array | Struct] = field(default_factory=dict)


def double_column(path: Path, rows: int) -> Array:
    """A ``rows``×1 double array whose float64 values are in the file at ``path``."""
    return Array(MX_DOUBLE, MI_DOUBLE, (rows, 1), 8 * rows, path=path)


def char_column(path: Path, rows: int) -> Array:
    """A ``rows``×1 char array (one ASCII character a row) whose bytes are in the file at ``path``."""
    return Array(MX_CHAR, MI_UTF8, (rows, 1), rows, path=path)


def scalar(value: float) -> Array:
    return Array(MX_DOUBLE, MI_DOUBLE, (1, 1), 8, data=struct.pack("<d", value))


def text(value: str) -> Array:
    """A 1×n char array of ``value`` (0×0 when empty)."""
    data = value.encode("utf-8")
    return Array(MX_CHAR, MI_UTF8, (1 if value else 0, len(value)), len(data), data=data)


def _body_size(value: Array | Struct, name: str) -> int:
    """The bytes of an ``miMATRIX`` element's data (without its tag)."""
    size = 16 + 16 + _element_size(len(name))              # flags, 2 dimensions, name
    if isinstance(value, Array):
        return size + _element_size(value.nbytes)
    size += 8 + _element_size(_MAX_FIELD_NAME_BYTES * len(value.fields))  # name length (small element), names
    return size + sum(8 + _body_size(item, "") for item in value.fields.values())


def _tag(out: BinaryIO, data_type: int, nbytes: int) -> None:
    out.write(struct.pack("<II", data_type, nbytes))


def _element(out: BinaryIO, data_type: int, data: bytes) -> None:
    _tag(out, data_type, len(data))
    out.write(data + bytes(_padded(len(data)) - len(data)))


def _matrix(out: BinaryIO, value: Array | Struct, name: str) -> None:
    _tag(out, MI_MATRIX, _body_size(value, name))
    mx_class = value.mx_class if isinstance(value, Array) else MX_STRUCT
    dims = value.dims if isinstance(value, Array) else (1, 1)
    _element(out, MI_UINT32, struct.pack("<II", mx_class, 0))
    _element(out, MI_INT32, struct.pack("<ii", *dims))
    _element(out, MI_INT8, name.encode("ascii"))
    if isinstance(value, Struct):
        out.write(struct.pack("<HHi", MI_INT32, 4, _MAX_FIELD_NAME_BYTES))     # the small element format
        _element(out, MI_INT8, b"".join(f.encode("ascii").ljust(_MAX_FIELD_NAME_BYTES, b"\0")
                                        for f in value.fields))
        for item in value.fields.values():
            _matrix(out, item, "")
        return
    _tag(out, value.data_type, value.nbytes)
    if value.data is not None:
        out.write(value.data)
    else:
        with value.path.open("rb") as source:
            shutil.copyfileobj(source, out, COPY_BLOCK_BYTES)
    out.write(bytes(_padded(value.nbytes) - value.nbytes))


def check_size(name: str, value: Array | Struct) -> None:
    """Raise :class:`MatSizeError` when variable ``name`` is over :data:`MAX_ELEMENT_BYTES`."""
    size = _body_size(value, name)
    if size > MAX_ELEMENT_BYTES:
        raise MatSizeError(f"variable {name!r} would take {size / 2**30:.2f} GiB: a v5 MAT-file holds at most "
                           f"2 GiB a variable (export the run as .h5 instead)")


def _check_names(variables: dict[str, Array | Struct]) -> None:
    for name, value in variables.items():
        if not name.isascii() or not name.isidentifier() or len(name) >= _MAX_FIELD_NAME_BYTES:
            raise ValueError(f"{name!r} is not a MATLAB name")
        if isinstance(value, Struct):
            _check_names(value.fields)


def write(out: BinaryIO, variables: dict[str, Array | Struct], description: str) -> None:
    """Write a MAT-file of ``variables`` (name → :class:`Array` or :class:`Struct`) to ``out``.

    Raises
    ------
    MatSizeError
        A variable over :data:`MAX_ELEMENT_BYTES`; checked before anything is written.
    ValueError
        A name that is not a MATLAB identifier.
    """
    _check_names(variables)
    for name, value in variables.items():
        check_size(name, value)
    header = f"MATLAB 5.0 MAT-file, {description}".encode("ascii", "replace")[:HEADER_TEXT_BYTES]
    out.write(header.ljust(HEADER_TEXT_BYTES, b" ") + bytes(8) + struct.pack("<H2s", 0x0100, b"IM"))
    for name, value in variables.items():
        _matrix(out, value, name)
