"""The worker's state in POSIX shared memory: a seqlock snapshot and a sample ring.

The control worker is the only writer; the backend attaches read-only and never
blocks it (DESIGN §2). One segment, little-endian, each area 64-byte aligned:

| offset | type | field |
|---|---|---|
| 0 | `8s` | magic `b"LBCBSHM\\0"` |
| 8 | `u32` | layout version (`LAYOUT_VERSION`) |
| 12 | `u32` | header size H, bytes (= offset of the snapshot area) |
| 16 | `i64` | writer pid (0 once the writer has closed) |
| 24 | `u64` | heartbeat: snapshots published so far |
| 32 | `u64` | snapshot sequence counter (odd while the writer copies) |
| 40 | `u64` | ring write index: samples appended so far |
| 48 | `u32` | boxes B (1..3) |
| 52 | `u32` | number of signals S |
| 56 | `u32` | number of ring signals R |
| 60 | `u32` | ring row width W, float64 values |
| 64 | `u64` | ring capacity C, samples |
| 72 | `u64` | snapshot offset (= H) |
| 80 | `u64` | snapshot size, bytes |
| 88 | `u64` | ring offset |
| 96 | 32 bytes | reserved (zero) |
| 128 | S × 64 | signal table |
| 128 + 64 S | R × 64 | ring table |
| H | `f64[]` | snapshot: each signal at its table offset |
| ring offset | `f64[C + 1, W]` | ring: sample i in row i % (C + 1) |

A table entry (64 bytes): name `24s`, unit `24s` (UTF-8, NUL-padded), `u32`
offset (snapshot: bytes from the area start; ring: first column), `u8` integer
flag, `u8` per-box flag, `u8` ndim, pad, `u16` × 2 dims, 4 pad bytes. A per-box
signal of per-box shape `s` has shape `(B, *s)`, box-major. A unit is one unit
or a comma-separated list, one per element. Integers are stored as float64
(exact below 2**53). With one box the snapshot is 110 float64 (880 bytes), a
default ring row 32 float64. Magic, version, header size and pid keep their
offsets in every version, so a writer can reclaim a stale segment of any.

Seqlock: the writer makes the counter odd, copies its staged values into the
snapshot area, makes it even. A reader copies the area between two reads of
the counter and retries while it was odd or changed. CPython and numpy emit no
memory fences; this relies on x86-64 keeping stores (and loads) in program
order. Ring: the writer fills row ``i % (C + 1)``, then publishes index
``i + 1``; a reader copies, re-reads the index and drops the rows the writer
may have been overwriting meanwhile. The spare row keeps the newest C samples
readable while the writer fills the next one.

Neither side registers the segment with ``multiprocessing``'s resource tracker
(on Python < 3.13 it would unlink a reader's segment when the reader exits, and
a crashed writer's tracker could unlink its successor's segment by name). The
writer unlinks in ``close()``, or at interpreter exit / garbage collection if
never closed; a segment left by a killed writer (SIGKILL, or SIGTERM without a
handler calling ``close()``) is reclaimed by the next ``SharedStateWriter.create``
with the same name.
"""

from __future__ import annotations

import os
import struct
import sys
import time
import weakref
from collections.abc import Mapping, Sequence
from multiprocessing import resource_tracker, shared_memory
from typing import NamedTuple

import _posixshmem
import numpy as np

from control_worker.processes import pid_alive

MAGIC = b"LBCBSHM\0"
LAYOUT_VERSION = 3
MAX_BOXES = 3
_PREFIX = struct.Struct("<8sIIqQQQ")        # offset 0..48
_GEOMETRY = struct.Struct("<IIIIQQQQ")      # offset 48..96
_ENTRY = struct.Struct("<24s24sIBBBxHH4x")  # one table entry, 64 bytes
_TABLE = 128
_POSE, _LOAD = "m,m,m,rad,rad,rad", "N,N,N,N·m,N·m,N·m"


class Signal(NamedTuple):
    """A snapshot signal. ``shape`` is the full shape, ``(boxes, ...)`` when
    ``per_box``; ``offset`` is in bytes from the snapshot start (in a ring
    table: the signal's first column)."""

    name: str
    unit: str
    shape: tuple[int, ...]
    per_box: bool = False
    integer: bool = False
    offset: int = 0

    @property
    def size(self) -> int:
        """Number of float64 values."""
        return int(np.prod(self.shape, dtype=int))


# The signal list, per-box shapes without the box axis. Stiffness rows are loads
# (N, N·m), columns displacements (m, rad): elements in N/m, N/rad, N·m/m, N·m/rad.
SIGNALS: tuple[Signal, ...] = (
    Signal("time", "s", ()),
    Signal("wall_time", "s", ()),
    Signal("step", "", (), integer=True),
    Signal("substep", "", (), integer=True),
    Signal("iteration", "", (), integer=True),
    Signal("phase", "code", (), integer=True),
    Signal("actuator_command", "m", (6,), per_box=True),
    Signal("stroke", "m", (6,), per_box=True),
    Signal("force", "N", (6,), per_box=True),
    Signal("servo_error", "m", (6,), per_box=True),
    Signal("cartesian_target", _POSE, (6,), per_box=True),
    Signal("cartesian_command", _POSE, (6,), per_box=True),
    Signal("measured_displacement", _POSE, (6,), per_box=True),
    Signal("measured_load", _LOAD, (6,), per_box=True),
    Signal("stiffness", "N|N·m / m|rad", (6, 6), per_box=True),
    Signal("limit_state", "bits", (), per_box=True, integer=True),
    Signal("pressure_state", "code", (), per_box=True, integer=True),
    Signal("period_s", "s", ()),
    Signal("compute_s", "s", ()),
    Signal("lateness_s", "s", ()),
    Signal("overruns", "", (), integer=True),
    Signal("late_ticks", "", (), integer=True),
    Signal("max_lateness_s", "s", ()),
    Signal("interruptions", "", (), integer=True),      # plans and steps the worker ended early
    # The last recorded step's pose and loads (what its journal record holds: the hold's
    # averages, Eq. 5.6, or, held_averaged 0, where a step ended early held) and the
    # controller's time it was recorded at, published from the tick it ended in.
    Signal("held_displacement", _POSE, (6,), per_box=True),
    Signal("held_load", _LOAD, (6,), per_box=True),
    Signal("held_time", "s", (), per_box=True),
    Signal("held_averaged", "", (), per_box=True, integer=True),
)
#: The worker's phases: the "phase" signal is the index of one of them.
PHASES = ("idle", "balancing", "ramp", "converge", "hold", "mixed-iteration",
          "function-generator", "fault", "e-stop", "stopped", "watchdog-hold", "continuous")
PHASE_CODES = {name: code for code, name in enumerate(PHASES)}

DEFAULT_RING_SIGNALS = ("time", "phase", "stroke", "force", "measured_displacement",
                        "measured_load", "actuator_command")


class SharedStateError(RuntimeError):
    """Base class of the shared-state errors."""


class LayoutError(SharedStateError):
    """Not an LBCB state segment, or another layout version."""


class SegmentInUseError(SharedStateError):
    """A live writer owns the segment name."""


class SnapshotTimeoutError(SharedStateError):
    """No consistent snapshot in time (writer stalled, or died mid-copy)."""


class ReaderClosedError(SharedStateError):
    """A read from a reader already closed (another thread re-attached after a worker restart)."""


class Samples(NamedTuple):
    """Ring rows for a reader: ``rows`` ``(n, sample_size)``, row j is sample
    ``next_index - n + j``; pass ``next_index`` to the next ``samples_since``;
    ``lost`` counts requested samples already overwritten."""

    next_index: int
    rows: np.ndarray
    lost: int


def _align(n: int) -> int:
    return (n + 63) & ~63


def _unlink(path: str, owner: int) -> None:
    """Unlink segment ``path`` if this is process ``owner`` (not a forked child)."""
    if os.getpid() == owner:
        try:
            _posixshmem.shm_unlink(path)
        except FileNotFoundError:
            pass


def _open(name: str, create: bool, size: int = 0) -> shared_memory.SharedMemory:
    """Open a segment without leaving it registered with the resource tracker."""
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name, create=create, size=size, track=False)
    shm = shared_memory.SharedMemory(name, create=create, size=size)
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001
    return shm


class _Layout(NamedTuple):
    boxes: int
    capacity: int
    signals: tuple[Signal, ...]
    ring: tuple[Signal, ...]
    sample_size: int
    header_size: int
    snapshot_size: int
    ring_offset: int

    @property
    def total_size(self) -> int:
        return self.ring_offset + (self.capacity + 1) * self.sample_size * 8

    @classmethod
    def build(cls, boxes: int, capacity: int, ring_names: Sequence[str]) -> _Layout:
        if not 1 <= boxes <= MAX_BOXES or capacity < 1:
            raise ValueError(f"need 1 ≤ boxes ≤ {MAX_BOXES}, capacity ≥ 1; got {boxes}, {capacity}")
        signals, offset = [], 0
        for s in SIGNALS:
            signals.append(s._replace(shape=(boxes, *s.shape) if s.per_box else s.shape, offset=offset))
            offset += 8 * signals[-1].size
        by_name = {s.name: s for s in signals}
        if not ring_names or len(set(ring_names)) != len(ring_names) or set(ring_names) - set(by_name):
            raise ValueError(f"ring signals must be distinct signal names, got {list(ring_names)}")
        ring, column = [], 0
        for n in ring_names:
            ring.append(by_name[n]._replace(offset=column))
            column += ring[-1].size
        header = _align(_TABLE + _ENTRY.size * (len(signals) + len(ring)))
        return cls(boxes, capacity, tuple(signals), tuple(ring), column, header, offset,
                   _align(header + offset))

    def write(self, buf: memoryview) -> None:
        """Write the header, all but the magic (the writer sets it last)."""
        _PREFIX.pack_into(buf, 0, bytes(8), LAYOUT_VERSION, self.header_size, os.getpid(), 0, 0, 0)
        _GEOMETRY.pack_into(buf, 48, self.boxes, len(self.signals), len(self.ring), self.sample_size,
                            self.capacity, self.header_size, self.snapshot_size, self.ring_offset)
        for i, s in enumerate(self.signals + self.ring):
            base = s.shape[1:] if s.per_box else s.shape
            _ENTRY.pack_into(buf, _TABLE + i * _ENTRY.size, s.name.encode(), s.unit.encode(),
                             s.offset, s.integer, s.per_box, len(base), *(*base, 0, 0)[:2])

    @classmethod
    def parse(cls, buf: memoryview, size: int) -> _Layout:
        if size < _TABLE:
            raise LayoutError(f"segment of {size} bytes is too small for an LBCB header")
        magic, version, header, *_ = _PREFIX.unpack_from(buf, 0)
        if magic != MAGIC:
            raise LayoutError(f"not an LBCB state segment (magic {magic!r}), or its writer is starting")
        if version != LAYOUT_VERSION:
            raise LayoutError(f"segment has layout version {version}, this code reads {LAYOUT_VERSION}: "
                              "run the worker and the backend from the same release")
        boxes, n_sig, n_ring, width, capacity, snap_off, snap_size, ring_off = \
            _GEOMETRY.unpack_from(buf, 48)
        if snap_off != header or not _TABLE + _ENTRY.size * (n_sig + n_ring) <= header <= size:
            raise LayoutError(f"inconsistent header: {n_sig} + {n_ring} entries, size {header}")
        entries = []
        for i in range(n_sig + n_ring):
            name, unit, offset, integer, per_box, ndim, *dims = \
                _ENTRY.unpack_from(buf, _TABLE + i * _ENTRY.size)
            shape = (boxes, *dims[:ndim]) if per_box else tuple(dims[:ndim])
            entries.append(Signal(name.rstrip(b"\0").decode(), unit.rstrip(b"\0").decode(), shape,
                                  bool(per_box), bool(integer), offset))
        layout = cls(boxes, capacity, tuple(entries[:n_sig]), tuple(entries[n_sig:]), width,
                     header, snap_size, ring_off)
        if layout.total_size > size:
            raise LayoutError(f"inconsistent header: needs {layout.total_size} bytes, has {size}")
        return layout


class _Segment:
    """What writer and reader share: the mapping, the layout, the views."""

    def __init__(self, shm: shared_memory.SharedMemory, layout: _Layout):
        self._shm, self._layout, buf = shm, layout, shm.buf
        self._pid = np.ndarray((1,), np.int64, buf, 16)
        self._counters = np.ndarray((3,), np.uint64, buf, 24)  # heartbeat, seq, write index
        self._snap = np.ndarray((layout.snapshot_size // 8,), np.float64, buf, layout.header_size)
        self._ring = np.ndarray((layout.capacity + 1, layout.sample_size), np.float64, buf,
                                layout.ring_offset)

    name = property(lambda self: self._shm.name, doc="Segment name.")
    boxes = property(lambda self: self._layout.boxes, doc="Number of boxes.")
    capacity = property(lambda self: self._layout.capacity, doc="Ring capacity, rows.")
    sample_size = property(lambda self: self._layout.sample_size, doc="Ring row, float64 values.")

    def signals(self) -> dict[str, Signal]:
        """Metadata (name, unit, shape, flags, offset) of every snapshot signal."""
        return {s.name: s for s in self._layout.signals}

    def ring_signals(self) -> dict[str, Signal]:
        """Metadata of the ring columns; ``offset`` is a signal's first column."""
        return {s.name: s for s in self._layout.ring}

    def unpack(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Split ring rows ``(n, sample_size)`` into arrays ``(n, *shape)`` by signal."""
        return {s.name: rows[:, s.offset:s.offset + s.size].reshape((len(rows), *s.shape))
                for s in self._layout.ring}

    def _release(self) -> None:
        """Drop the views and unmap. If a view is still on the stack (close()
        from a signal handler), the mapping goes with the process."""
        self._pid = self._counters = self._snap = self._ring = None
        try:
            self._shm.close()
        except BufferError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SharedStateWriter(_Segment):
    """The worker's side. ``values`` maps each signal name to a writable float64
    array of its shape (per-box: ``(boxes, ...)``, box b is ``values[name][b]``),
    a view of a private staging buffer. Per tick: fill ``values`` in place (or
    pass a dict), ``publish()``, ``append_sample()``; nothing is allocated."""

    @classmethod
    def create(cls, name: str, boxes: int = 1, capacity: int = 60_000,
               ring_signals: Sequence[str] | None = None) -> SharedStateWriter:
        """Create segment ``name``, reclaiming a stale one left by a dead writer.

        Parameters
        ----------
        name : str
            Segment name (``/dev/shm/<name>`` on Linux).
        boxes : int
            Number of boxes, 1..3.
        capacity : int
            Ring rows (60,000: 60 s at 1 kHz).
        ring_signals : sequence of str, optional
            Signals of a ring row, default ``DEFAULT_RING_SIGNALS``; a per-box
            signal takes every box.

        Raises
        ------
        SegmentInUseError
            A live process owns ``name``.
        LayoutError
            ``name`` exists and is not an LBCB state segment.
        """
        layout = _Layout.build(boxes, capacity, tuple(ring_signals or DEFAULT_RING_SIGNALS))
        try:
            shm = _open(name, True, layout.total_size)
        except FileExistsError:
            old = _open(name, False)
            prefix = bytes(old.buf[:_PREFIX.size]).ljust(_PREFIX.size, b"\0")
            old.close()
            magic, _, _, pid, *_ = _PREFIX.unpack(prefix)
            if magic != MAGIC:
                raise LayoutError(f"{name!r} exists and is not an LBCB state segment; "
                                  f"remove /dev/shm/{name} if it is stale") from None
            if pid_alive(pid):
                raise SegmentInUseError(f"{name!r} belongs to a running writer, pid {pid}") from None
            _posixshmem.shm_unlink(old._name)  # noqa: SLF001
            shm = _open(name, True, layout.total_size)
        layout.write(shm.buf)
        writer = cls(shm, layout)
        # Touch every page now: no page fault inside a tick, and the resident
        # memory is flat from the first sample on.
        writer._ring.fill(0.0)
        shm.buf[:8] = MAGIC
        return writer

    def __init__(self, shm: shared_memory.SharedMemory, layout: _Layout):
        super().__init__(shm, layout)
        self._staging = np.zeros_like(self._snap)
        sig = {s.name: s for s in layout.signals}
        self.values: dict[str, np.ndarray] = {
            s.name: self._staging[s.offset // 8:s.offset // 8 + s.size].reshape(s.shape)
            for s in layout.signals}
        self._strict = {s.name for s in layout.signals if s.per_box} if layout.boxes > 1 else set()
        self._ring_index = np.concatenate(
            [np.arange(sig[r.name].size) + sig[r.name].offset // 8 for r in layout.ring])
        self._heartbeat = self._seq = self._written = 0
        self._closed = False
        self._unlink = weakref.finalize(self, _unlink, shm._name, os.getpid())  # noqa: SLF001

    def staging_index(self, names: Sequence[str], box: int = 0) -> np.ndarray:
        """Staging positions of the named signals, concatenated in order (box
        ``box`` of a per-box signal), for :meth:`stage`."""
        signals = {s.name: s for s in self._layout.signals}
        parts = []
        for name in names:
            sig = signals[name]
            size = sig.size // self.boxes if sig.per_box else sig.size
            start = sig.offset // 8 + (box * size if sig.per_box else 0)
            parts.append(np.arange(start, start + size))
        return np.concatenate(parts)

    def stage(self, index: np.ndarray, values: Sequence[float]) -> None:
        """Stage many values with one numpy call: ``values[k]`` goes to ``index[k]``."""
        self._staging[index] = values

    def publish(self, values: Mapping[str, object] | None = None) -> None:
        """Stage ``values`` (name → scalar or array, SI units), publish all signals.

        Signals left out keep their staged value. With more than one box a
        per-box value must have the full ``(boxes, ...)`` shape.
        """
        if self._closed:
            raise SharedStateError("publish() on a closed writer")
        if values:
            staged = self.values
            for key, value in values.items():
                if key in self._strict and np.ndim(value) != staged[key].ndim:
                    raise ValueError(f"{key}: give all {self.boxes} boxes, shape {staged[key].shape}")
                staged[key][...] = value
        counters = self._counters
        self._seq += 1
        counters[1] = self._seq                 # odd: copy in progress
        np.copyto(self._snap, self._staging)
        self._seq += 1
        counters[1] = self._seq                 # even: consistent
        self._heartbeat += 1
        counters[0] = self._heartbeat

    def append_sample(self, values: Sequence[float] | np.ndarray | None = None) -> None:
        """Append a ring row: ``values`` (``sample_size`` floats in ring-table
        order), by default the ring signals' staged values."""
        if self._closed:
            raise SharedStateError("append_sample() on a closed writer")
        row = self._ring[self._written % (self._layout.capacity + 1)]
        if values is None:
            np.take(self._staging, self._ring_index, out=row, mode="clip")
        else:
            row[:] = values
        self._written += 1
        self._counters[2] = self._written

    def close(self) -> None:
        """Mark the writer gone (pid 0), unlink and unmap. Idempotent, and safe
        to call from the worker's own SIGTERM handler."""
        if self._closed:
            return
        self._closed = True
        self._pid[0] = 0
        self._unlink()
        self._release()


class SharedStateReader(_Segment):
    """The backend's side: snapshots and ring rows; never writes, never unlinks."""

    @classmethod
    def attach(cls, name: str) -> SharedStateReader:
        """Attach to segment ``name``.

        Raises
        ------
        FileNotFoundError
            No such segment.
        LayoutError
            Not an LBCB state segment, or another layout version.
        """
        shm = _open(name, False)
        try:
            return cls(shm, _Layout.parse(shm.buf, shm.size))
        except LayoutError:
            shm.close()
            raise

    def __init__(self, shm: shared_memory.SharedMemory, layout: _Layout):
        super().__init__(shm, layout)
        self._fields = [(s.name, s.integer, s.offset // 8, s.offset // 8 + s.size, s.shape)
                        for s in layout.signals]
        self._field = {field[0]: field for field in self._fields}
        self._beat = (int(self._counters[0]), time.monotonic())

    heartbeat = property(lambda self: int(self._open_counters()[0]), doc="Snapshots published so far.")
    write_index = property(lambda self: int(self._open_counters()[2]), doc="Samples appended so far.")

    def _open_counters(self) -> np.ndarray:
        """The counters' view, or :class:`ReaderClosedError` once closed."""
        counters = self._counters
        if counters is None:
            raise ReaderClosedError(f"the reader is closed: {self.name!r} was detached (the worker restarted?)")
        return counters

    def snapshot_array(self, timeout_s: float = 0.2) -> np.ndarray:
        """A consistent copy of the snapshot area: float64, signal at ``offset // 8``.

        Raises
        ------
        SnapshotTimeoutError
            The counter stayed odd, or kept changing, for ``timeout_s`` seconds.
        """
        area = self._snap                   # read before the counters: close() drops them first
        counters = self._open_counters()
        out, deadline, tries = np.empty_like(area), None, 0
        while True:
            seq = counters[1]
            if not seq & 1:
                np.copyto(out, area)
                if counters[1] == seq:
                    return out
            tries, now = tries + 1, time.monotonic()
            if deadline is None:
                deadline = now + timeout_s
            elif now > deadline:
                raise SnapshotTimeoutError(
                    f"no consistent snapshot of {self.name!r} in {timeout_s} s ({tries} tries, sequence "
                    f"{int(counters[1])}): the writer is stalled or died while writing")
            time.sleep(0)

    def snapshot(self, timeout_s: float = 0.2,
                 names: Sequence[str] | None = None) -> dict[str, np.ndarray | float | int]:
        """Every signal by name (or only those in ``names``, all from the same tick: a fraction
        of the cost), SI units: float / int scalars, arrays of the signal's shape (int64 for
        integer signals). Errors as ``snapshot_array``; KeyError for a name not published."""
        fields = self._fields if names is None else [self._field[name] for name in names]
        raw, out = self.snapshot_array(timeout_s), {}
        for name, integer, start, stop, shape in fields:
            if not shape:
                out[name] = int(raw[start]) if integer else float(raw[start])
            else:
                value = raw[start:stop].reshape(shape)
                out[name] = value.astype(np.int64) if integer else value
        return out

    def _copy(self, lo: int, hi: int) -> Samples:
        """Copy samples [lo, hi), then drop those overwritten during the copy."""
        ring = self._ring                   # read before the counters: close() drops them first
        counters = self._open_counters()
        slots = len(ring)
        rows, a, b = np.empty((hi - lo, self._layout.sample_size)), lo % slots, hi % slots
        if hi > lo and b <= a:
            rows[:slots - a], rows[slots - a:] = ring[a:], ring[:b]
        else:
            rows[:] = ring[a:a + hi - lo]
        # the writer may be filling sample `index` now, in the slot of `index - slots`
        drop = min(hi - lo, max(0, int(counters[2]) - self._layout.capacity - lo))
        return Samples(hi, rows[drop:], drop)

    def samples_since(self, k: int) -> Samples:
        """Samples with index ≥ ``k`` still in the ring; ``lost`` counts the rest.

        Start with 0 (or ``write_index``, for "from now on"), then pass the
        returned ``next_index``.
        """
        hi = self.write_index
        if k > hi:
            raise ValueError(f"index {k} is ahead of the writer ({hi})")
        lo = max(k, hi - self._layout.capacity)
        got = self._copy(lo, hi)
        return got._replace(lost=got.lost + lo - k)

    def last(self, n: int) -> Samples:
        """The newest ``min(n, write_index, capacity)`` samples, less any
        overwritten during the copy (counted in ``lost``)."""
        hi = self.write_index
        return self._copy(max(0, hi - min(n, self._layout.capacity)), hi)

    def writer_alive(self, timeout_s: float = 0.5) -> bool:
        """Whether the writer's pid lives and its heartbeat moved in the last
        ``timeout_s`` seconds (counted from attach at first); False once closed."""
        pid = self._pid
        if pid is None or not pid_alive(int(pid[0])):
            return False
        counters = self._counters
        if counters is None:
            return False
        beat, now = int(counters[0]), time.monotonic()
        if beat != self._beat[0]:
            self._beat = (beat, now)
        return now - self._beat[1] < timeout_s

    def close(self) -> None:
        """Unmap; never unlinks. Idempotent."""
        if self._snap is not None:
            self._release()
