"""The continuous sample archive: chunks of rows, and decimated time-window queries.

Storage format of a chunk (:class:`backend.db.models.SampleChunk`): the rows,
shape ``(count, len(columns))``, packed row-major as little-endian float32
(``"<f4"``, the default) or float64 (``"<f8"``), then byte-shuffled and
zlib-compressed (``"szlib"``: all values' first bytes, then their second bytes,
..., zlib level 1) or stored as they are (``"none"``). ``columns[0]`` is ``"time"`` in s and is stored as the
offset from ``t_start``: float32 then resolves better than 1 µs in a chunk of
up to 8 s, at any absolute time. A chunk is one box's (``box``: A, B or C of a
station, A for a one-box setup); a run's chunks of one box all have the same
columns, and time never decreases within a chunk.

A station run's boxes (chunks of a box other than A) are queried one box at a
time (``box``: that box's columns, as a one-box run's) or together: then each
box's columns are prefixed with its name (``A.stroke.X1``, ``B.stroke.X1``) after
the one ``time`` column, and the boxes' rows are joined on one time axis. The
boxes' clocks are the station's (one epoch, one rate: tick k is at the same time
on every box, and the archive keeps the same ticks of each:
:mod:`backend.runtime.archive`), so rows of the boxes within
:data:`JOIN_TOLERANCE_S` of each other are one instant and make one row, at the
earliest of their times; a box without a sample at that instant has NaN (an empty
CSV field, null in JSON) in its columns. The join reads each box's chunks in time
order, a chunk at a time per box.

Decimation (:func:`query` with more rows in the window than ``max_points``):

- ``"minmax"`` (default): the window is cut into ``max_points // 2`` equal time
  buckets; each bucket with rows gives two rows: the per-column minima (its
  time the bucket's first sample time) then the per-column maxima (its time the
  last sample time); a bucket with one row gives that row. Every peak survives,
  which a plot needs; the rows are envelopes, not samples. NaNs are ignored.
- ``"stride"``: every k-th row, k = ⌈(rows in the chunks touched) / max_points⌉
  (for boxes joined, when their chunks hold more rows than ``max_points``, the
  joined rows are counted first, in a pass of their own); the rows are real
  samples, peaks between them are lost.

Both read one chunk at a time, so memory stays bounded for any window.
"""

from __future__ import annotations

import csv
import io
import math
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db.models import STATION_BOXES, SampleChunk, check_box
from backend.services.runs import get_run

TIME_COLUMN = "time"
DTYPES = {"float32": "<f4", "float64": "<f8"}
ZLIB_LEVEL = 1
METHODS = ("minmax", "stride")
# Boxes' samples this close in time are one instant of the station (s): float32 offsets
# in a chunk resolve better than 1 µs, and the archive keeps ticks at least 1 ms apart (at most 1 kHz).
JOIN_TOLERANCE_S = 1e-5
CSV_BLOCK_ROWS = 2000        # rows formatted at a time by :func:`csv_text`


# The SI unit of an archived column (``backend.runtime.archive``: "<signal>.<label>").
_SIGNAL_UNITS = {"time": "s", "phase": "", "stroke": "m", "force": "N", "actuator_command": "m"}
_POSE_LABELS = {"x": "m", "y": "m", "z": "m", "rx": "rad", "ry": "rad", "rz": "rad"}
_LOAD_LABELS = {"Fx": "N", "Fy": "N", "Fz": "N", "Mx": "N·m", "My": "N·m", "Mz": "N·m"}


def column_unit(column: str) -> str:
    """The SI unit of an archived column ("stroke.X1": "m", "measured_load.Mx": "N·m",
    a box's "B.stroke.X1": "m"), "" for a code or a count."""
    signal, _, label = column.partition(".")
    if signal in STATION_BOXES:
        return column_unit(label)
    if signal == "measured_displacement":
        return _POSE_LABELS.get(label, "")
    if signal == "measured_load":
        return _LOAD_LABELS.get(label, "")
    return _SIGNAL_UNITS.get(signal, "")


def _csv(rows: Iterable[list]) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return out.getvalue()


def _csv_header(columns: list[str]) -> str:
    return _csv([[f"{c} [{column_unit(c)}]" if column_unit(c) else c for c in columns]])


def _csv_rows(rows: np.ndarray) -> Iterator[str]:
    """``rows`` as CSV text, :data:`CSV_BLOCK_ROWS` rows a piece; NaN an empty field."""
    for start in range(0, len(rows), CSV_BLOCK_ROWS):
        yield _csv(["" if not math.isfinite(v) else repr(v) for v in row]
                   for row in rows[start:start + CSV_BLOCK_ROWS].tolist())


def csv_text(session: Session, run_id: int, t_from: float, t_to: float, max_points: int = 100_000,
             method: str = "stride", box: str | None = None) -> Iterator[str]:
    """A window as CSV text, piece by piece: one header row of the columns with their SI
    units in brackets ("time [s]", "stroke.X1 [m]", a station's "B.stroke.X1 [m]"; a code
    or count bare, "phase"), then its rows; a missing value (NaN) is an empty field.

    The window is :func:`query`'s (every box of a station run without ``box``). Checked
    before the first piece (:class:`InvalidQuery`, ValueError for an unknown box); by
    ``stride`` the rows go out as each chunk is read, in the order stored, never all held
    at once; by ``minmax`` the envelope (at most ``max_points`` rows) is made first.
    """
    check_query(max_points, method, t_from, t_to)
    source = _source(session, run_id, t_from, t_to, box)
    if method == "minmax":
        return iter([_csv_header(source.columns), *_csv_rows(_decimated(source, max_points, method).rows)])
    return _streamed_csv(source, max_points)


def _streamed_csv(source: _Source, max_points: int) -> Iterator[str]:
    yield _csv_header(source.columns)
    for rows in _strided(source.blocks, _stride(source, max_points, "stride")):
        yield from _csv_rows(rows)


class InvalidQuery(ValueError):
    """A sample query with an unknown method, fewer than two points or an empty time window."""


@dataclass(frozen=True)
class SampleWindow:
    """Rows of a time window (float64, shape ``(n, len(columns))``) and how they were decimated."""

    columns: list[str]
    rows: np.ndarray
    decimation: str  # "none", "minmax" or "stride"


def _check_rows(columns: list[str], rows: np.ndarray, t0: float, t1: float) -> None:
    if not columns or columns[0] != TIME_COLUMN or len(set(columns)) != len(columns):
        raise ValueError(f'columns must be unique names, the first "{TIME_COLUMN}"')
    if rows.ndim != 2 or rows.shape[0] == 0 or rows.shape[1] != len(columns):
        raise ValueError(f"rows must have shape (n >= 1, {len(columns)}), got {rows.shape}")
    time = rows[:, 0]
    if not (math.isfinite(t0) and math.isfinite(t1) and t0 <= t1):
        raise ValueError(f"bad chunk interval [{t0}, {t1}]")
    if not np.all(np.isfinite(time)) or np.any(np.diff(time) < 0) or time[0] < t0 or time[-1] > t1:
        raise ValueError(f"sample times must be finite, non-decreasing and within [{t0}, {t1}]")


def append_chunk(session: Session, run_id: int, t0: float, t1: float, columns: list[str], rows,
                 *, dtype: str = "float32", compress: bool = True, box: str = "A") -> SampleChunk:
    """Store a chunk of samples of a run, taken by box ``box`` of the station.

    Parameters
    ----------
    t0, t1 : float
        The chunk's time interval, s; every row's time lies within it.
    columns : list of str
        Column names, ``"time"`` first, the same for every chunk of the run's box.
    rows : array_like, shape (n, len(columns))
    dtype : {"float32", "float64"}
    compress : bool
        zlib-compress the packed rows.

    Raises
    ------
    RunNotFound
    ValueError
        Bad shapes, times, dtype or box, or columns unlike the box's earlier chunks in the run.
    """
    check_box(box)
    get_run(session, run_id)
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r}: use one of {', '.join(DTYPES)}")
    columns = list(columns)
    data = np.array(rows, dtype=np.float64)
    _check_rows(columns, data, t0, t1)
    earlier = session.scalar(select(SampleChunk.columns)
                             .where(SampleChunk.run_id == run_id, SampleChunk.box == box).limit(1))
    if earlier is not None and earlier != columns:
        raise ValueError(f"run {run_id} archives columns {earlier} of box {box}, not {columns}")
    data[:, 0] -= t0
    packed = data.astype(DTYPES[dtype])
    blob = zlib.compress(_shuffle(packed), ZLIB_LEVEL) if compress else packed.tobytes()
    chunk = SampleChunk(run_id=run_id, box=box, t_start=t0, t_end=t1, count=data.shape[0], columns=columns,
                        dtype=DTYPES[dtype], compression="szlib" if compress else "none", data=blob)
    session.add(chunk)
    session.commit()
    return chunk


def _shuffle(values: np.ndarray) -> bytes:
    """Byte-shuffle: all first bytes of the values, then all second bytes, ...

    Neighbouring samples share sign, exponent and leading mantissa bytes, so
    grouped they compress far better (measured: 72 % → 63 % of the raw size
    for the archive's float32 rows, zlib level 1).
    """
    return np.ascontiguousarray(values.reshape(-1).view(np.uint8).reshape(-1, values.itemsize).T).tobytes()


def _unshuffle(data: bytes, dtype: str, shape: tuple[int, int]) -> np.ndarray:
    itemsize = np.dtype(dtype).itemsize
    planes = np.frombuffer(data, dtype=np.uint8).reshape(itemsize, -1)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(shape)


def _decode(blob: bytes, meta) -> np.ndarray:
    """A chunk's rows as float64, shape ``(count, len(columns))``, with absolute times."""
    shape = (meta.count, len(meta.columns))
    if meta.compression == "szlib":
        rows = _unshuffle(zlib.decompress(blob), meta.dtype, shape)
    else:
        rows = np.frombuffer(blob, dtype=meta.dtype).reshape(shape)
    rows = rows.astype(np.float64)
    rows[:, 0] += meta.t_start
    return rows


class _MinMax:
    """Per-bucket minima and maxima over equal time buckets of ``[lo, hi]``."""

    def __init__(self, buckets: int, width: int, lo: float, hi: float):
        self.lo, self.step = lo, (hi - lo) / buckets or 1.0
        # NaN start values: fmin / fmax ignore NaNs, so a column stays NaN only
        # where a bucket has no number in it.
        self.mins = np.full((buckets, width), np.nan)
        self.maxs = np.full((buckets, width), np.nan)
        self.counts = np.zeros(buckets, dtype=np.int64)

    def add(self, rows: np.ndarray) -> None:
        """Fold in rows in time order."""
        if len(rows) == 0:
            return
        index = np.clip(((rows[:, 0] - self.lo) / self.step).astype(np.int64), 0, len(self.counts) - 1)
        starts = np.flatnonzero(np.r_[True, index[1:] != index[:-1]])
        buckets = index[starts]
        self.mins[buckets] = np.fmin(self.mins[buckets], np.fmin.reduceat(rows, starts, axis=0))
        self.maxs[buckets] = np.fmax(self.maxs[buckets], np.fmax.reduceat(rows, starts, axis=0))
        self.counts[buckets] += np.diff(np.r_[starts, len(index)])

    def rows(self) -> np.ndarray:
        """Minima then maxima of each bucket with rows (only one row for a bucket of one)."""
        used = np.flatnonzero(self.counts)
        pairs = np.stack((self.mins[used], self.maxs[used]), axis=1).reshape(-1, self.mins.shape[1])
        keep = np.stack((np.ones(len(used), dtype=bool), self.counts[used] > 1), axis=1).reshape(-1)
        return pairs[keep]


def sampled_boxes(session: Session, run_id: int) -> list[str]:
    """The boxes a run has samples of, in order."""
    return list(session.scalars(select(SampleChunk.box).where(SampleChunk.run_id == run_id)
                                .distinct().order_by(SampleChunk.box)))


@dataclass
class _Source:
    """A window's columns, its rows as blocks in time order (each the rows of a chunk in the
    window, or of joined boxes' chunks), how many rows its chunks hold at most, the time
    span they cover in it (``lo``..``hi``; None without rows), and for joined boxes how to
    count the joined rows (a pass of their own)."""

    columns: list[str]
    blocks: Iterator[np.ndarray]
    count: int
    lo: float | None = None
    hi: float | None = None
    recount: Callable[[], int] | None = None


def check_query(max_points: int, method: str, t_from: float, t_to: float) -> None:
    """Raise :class:`InvalidQuery` for an unknown method, fewer than two points or an empty window."""
    if method not in METHODS:
        raise InvalidQuery(f"method {method!r}: use one of {', '.join(METHODS)}")
    if max_points < 2 or not t_from <= t_to:
        raise InvalidQuery("need max_points >= 2 and t_from <= t_to")


def _source(session: Session, run_id: int, t_from: float, t_to: float, box: str | None,
            on_chunk: Callable[[], None] | None = None) -> _Source:
    """One box's window (``box``, or a run whose samples are box A's alone), else every box's
    joined; ``on_chunk`` called after each chunk is read."""
    boxes = [check_box(box)] if box is not None else sampled_boxes(session, run_id)
    if len(boxes) == 1 and (box is not None or boxes == ["A"]):
        return _box_source(session, run_id, boxes[0], t_from, t_to, on_chunk)
    if not boxes:
        return _Source([], iter(()), 0)
    sources = [_box_source(session, run_id, b, t_from, t_to, on_chunk) for b in boxes]
    columns = [TIME_COLUMN] + [f"{b}.{c}" for b, source in zip(boxes, sources, strict=True)
                               for c in source.columns[1:]]
    spans = [s for s in sources if s.lo is not None]

    def recount() -> int:
        again = [_box_source(session, run_id, b, t_from, t_to) for b in boxes]
        return sum(len(rows) for rows in _joined([s.blocks for s in again], [len(s.columns) for s in again]))
    return _Source(columns, _joined([s.blocks for s in sources], [len(s.columns) for s in sources]),
                   sum(s.count for s in sources), min((s.lo for s in spans), default=None),
                   max((s.hi for s in spans), default=None), recount)


def _box_source(session: Session, run_id: int, box: str, t_from: float, t_to: float,
                on_chunk: Callable[[], None] | None = None) -> _Source:
    """Box ``box``'s chunks in the window, read one at a time as the blocks are taken
    (``on_chunk`` called after each)."""
    meta = session.execute(
        select(SampleChunk.id, SampleChunk.t_start, SampleChunk.t_end, SampleChunk.count, SampleChunk.columns,
               SampleChunk.dtype, SampleChunk.compression)
        .where(SampleChunk.run_id == run_id, SampleChunk.box == box, SampleChunk.t_end >= t_from,
               SampleChunk.t_start <= t_to)
        .order_by(SampleChunk.t_start, SampleChunk.id)).all()
    if not meta:
        columns = session.scalar(select(SampleChunk.columns)
                                 .where(SampleChunk.run_id == run_id, SampleChunk.box == box).limit(1))
        return _Source(columns or [], iter(()), 0)

    def blocks() -> Iterator[np.ndarray]:
        for m in meta:
            rows = _decode(session.scalar(select(SampleChunk.data).where(SampleChunk.id == m.id)), m)
            if on_chunk is not None:
                on_chunk()
            yield rows[(rows[:, 0] >= t_from) & (rows[:, 0] <= t_to)]
    return _Source(meta[0].columns, blocks(), sum(m.count for m in meta), max(t_from, meta[0].t_start),
                   min(t_to, max(m.t_end for m in meta)))


@dataclass
class RunStream:
    """Every sample of a run (of one box, or a station's boxes joined): the columns, and the
    rows as float64 blocks in time order, one stored chunk (or joined boxes' round) at a time."""

    columns: list[str]
    blocks: Iterator[np.ndarray]


def run_stream(session: Session, run_id: int, box: str | None = None,
               on_chunk: Callable[[], None] | None = None) -> RunStream:
    """Every row of the run's samples, as :func:`csv_text` of the whole run gives them
    (``box``: that box's; without it a station run's boxes joined, columns prefixed), never
    all held at once; ``on_chunk`` is called after each stored chunk is read. A run without
    samples has no columns. Raises ValueError for an unknown box."""
    source = _source(session, run_id, -math.inf, math.inf, box, on_chunk)
    return RunStream(source.columns, source.blocks)


def count_chunks(session: Session, run_id: int) -> int:
    """How many chunks the run's samples are stored in (every box's)."""
    return session.scalar(select(func.count()).select_from(SampleChunk).where(SampleChunk.run_id == run_id))


def _joined(streams: list[Iterator[np.ndarray]], widths: list[int]) -> Iterator[np.ndarray]:
    """The boxes' row blocks (each box's in time order) joined on one time axis, in time order.

    The box that has read least far reads its next block; then the rows up to where every
    box has read (less :data:`JOIN_TOLERANCE_S`, so an instant is never cut in two) are
    joined (:func:`_join`) and given out, the others kept for the next round."""
    buffers = [np.empty((0, width)) for width in widths]
    reading = list(range(len(streams)))
    while reading:
        behind = min(reading, key=lambda b: buffers[b][-1, 0] if len(buffers[b]) else -math.inf)
        block = next(streams[behind], None)
        if block is None:
            reading.remove(behind)
        else:
            buffers[behind] = np.concatenate((buffers[behind], block))
        if any(len(buffers[b]) == 0 for b in reading):
            continue
        horizon = min((buffers[b][-1, 0] for b in reading), default=math.inf)
        rows, buffers = _join(buffers, horizon - JOIN_TOLERANCE_S)
        if len(rows):
            yield rows


def _join(buffers: list[np.ndarray], before: float) -> tuple[np.ndarray, list[np.ndarray]]:
    """The instants of the boxes' rows that end before ``before``, one row each (the instant's
    earliest time, then every box's columns, NaN where a box has no row in it), and each box's
    rows left over. An instant: times in a chain of gaps no longer than :data:`JOIN_TOLERANCE_S`."""
    width = 1 + sum(buffer.shape[1] - 1 for buffer in buffers)
    times = np.concatenate([buffer[:, 0] for buffer in buffers])
    if len(times) == 0:
        return np.empty((0, width)), buffers
    order = np.argsort(times, kind="stable")
    ordered = times[order]
    first = np.r_[True, np.diff(ordered) > JOIN_TOLERANCE_S]
    instant = np.empty(len(times), dtype=np.int64)
    instant[order] = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], len(ordered)] - 1
    done = int(np.count_nonzero(ordered[ends] < before))
    rows = np.full((done, width), np.nan)
    rows[:, 0] = ordered[starts[:done]]
    column, offset, left = 1, 0, []
    for buffer in buffers:
        mine = instant[offset:offset + len(buffer)]
        given = mine < done
        rows[mine[given], column:column + buffer.shape[1] - 1] = buffer[given, 1:]
        left.append(buffer[~given])
        column, offset = column + buffer.shape[1] - 1, offset + len(buffer)
    return rows, left


def _stride(source: _Source, max_points: int, method: str) -> int:
    """k of the ``stride`` method (1 for ``minmax``): the joined rows counted when the
    chunks' rows are more than ``max_points``."""
    if method != "stride":
        return 1
    stride = math.ceil(source.count / max_points)
    if stride > 1 and source.recount is not None:
        stride = max(1, math.ceil(source.recount() / max_points))
    return stride


def _strided(blocks: Iterable[np.ndarray], stride: int) -> Iterator[np.ndarray]:
    """Every ``stride``-th row of the blocks, counted across them."""
    seen = 0
    for rows in blocks:
        if stride > 1:
            rows, seen = rows[(seen + np.arange(len(rows))) % stride == 0], seen + len(rows)
        yield rows


def query(session: Session, run_id: int, t_from: float, t_to: float, max_points: int = 2000,
          method: str = "minmax", box: str | None = None) -> SampleWindow:
    """The samples of a run with ``t_from <= time <= t_to``, at most ``max_points`` rows.

    Returns every row in time order when they are few enough, else decimates
    by ``method`` (see the module docstring). ``box``: that box's samples only; without
    it a station run's boxes joined, their columns prefixed (the module docstring), a
    one-box run's as they are. An empty window has the run's
    columns (none when it has no chunks) and no rows. Raises :class:`InvalidQuery`,
    and ValueError for an unknown box.
    """
    check_query(max_points, method, t_from, t_to)
    return _decimated(_source(session, run_id, t_from, t_to, box), max_points, method)


def _decimated(source: _Source, max_points: int, method: str) -> SampleWindow:
    """The window of ``source``, decimated to at most ``max_points`` rows by ``method``."""
    width = len(source.columns)
    if width == 0:                               # a run without samples
        return SampleWindow([], np.empty((0, 0)), "none")
    pending: list[np.ndarray] = [np.empty((0, width))]
    pending_count, envelope = 0, None
    stride = _stride(source, max_points, method)
    for rows in _strided(source.blocks, stride):
        if envelope is not None:
            envelope.add(rows)
            continue
        pending.append(rows)
        pending_count += len(rows)
        if method == "minmax" and pending_count > max_points:
            envelope = _MinMax(max_points // 2, width, source.lo, source.hi)
            for block in pending:
                envelope.add(block)
    if envelope is not None:
        return SampleWindow(source.columns, envelope.rows(), "minmax")
    rows = np.concatenate(pending)
    return SampleWindow(source.columns, rows[np.argsort(rows[:, 0], kind="stable")],
                        "stride" if stride > 1 else "none")
