"""The continuous archive: new ring samples, decimated, stored in the open run once a second.

The worker's sample ring (shared memory) holds the last seconds at the loop
rate; every :data:`PERIOD_S` the samples written since the last pass are
decimated by a stride to ``archive_rate_hz`` and appended to the open run as
one chunk (:func:`backend.services.samples.append_chunk`). Without an open run
nothing is kept. A run's start, stop and reopening flush the archive first
(:meth:`SampleArchive.flush`), so the samples up to that moment go to the run
that was open while they were taken: a run shorter than a pass keeps its data.

A station has one archive per box (``box_id``), each storing its box's chunks. The
stride keeps the ticks that are multiples of it on the controller's clock, not
every stride-th row from wherever a pass began, and a kept row's time is its tick's
(k·period: the loop woke late by its jitter, µs, a millisecond under load): the
boxes of a station tick on one clock, so their archives keep the same instants at
the same times, which the joined query of the boxes
(:func:`backend.services.samples.query`) meets on one time axis.
"""

from __future__ import annotations

import asyncio
import threading

import anyio.from_thread
import numpy as np
from sqlalchemy.orm import sessionmaker
from starlette.concurrency import run_in_threadpool

from backend.db.models import check_box
from backend.runtime.telemetry import TelemetryHub
from backend.services import runs, samples
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES

PERIOD_S = 1.0
DEFAULT_TICK_S = 1e-3        # the loop period assumed before the worker has published one
RING_COLUMNS = {"stroke": ACTUATOR_NAMES, "force": ACTUATOR_NAMES, "actuator_command": ACTUATOR_NAMES,
                "measured_displacement": DOF_NAMES, "measured_load": ("Fx", "Fy", "Fz", "Mx", "My", "Mz")}


def ticks_of(time_s: np.ndarray, tick_s: float) -> np.ndarray:
    """The ticks of ring rows (their times, s, over the loop period ``tick_s``, rounded:
    tick k is at k·tick_s, the loop woke a little after it)."""
    return np.rint(np.asarray(time_s) / tick_s).astype(np.int64)


def on_stride(time_s: np.ndarray, tick_s: float, stride: int) -> np.ndarray:
    """Which ring rows are on ticks that are multiples of ``stride``."""
    return ticks_of(time_s, tick_s) % stride == 0


def chunk_columns(columns: dict[str, np.ndarray], signals, keep) -> tuple[list[str], np.ndarray]:
    """The ring rows ``keep`` picks (a slice or a mask) as one 2-D block and its column names
    (``stroke.X1``, ...)."""
    names, blocks = [], []
    for name in signals:
        values = columns[name][keep]
        if values.ndim == 1:
            names.append(name)
            blocks.append(values[:, None])
        else:
            flat = values.reshape(len(values), -1)
            labels = RING_COLUMNS.get(name, [str(i) for i in range(flat.shape[1])])
            names += [f"{name}.{label}" for label in labels]
            blocks.append(flat)
    return names, np.hstack(blocks)


def store_chunk(make_session: sessionmaker, names: list[str], rows: np.ndarray, box: str = "A") -> None:
    """Append ``rows`` (first column: the controller's time in s) of box ``box`` to the open
    run, if there is one, on the run's time axis (its ``time_offset_s`` added)."""
    with make_session() as session:
        run = runs.open_run(session)
        if run is not None and len(rows):
            rows = np.array(rows, dtype=np.float64)
            rows[:, 0] += run.time_offset_s
            samples.append_chunk(session, run.id, float(rows[0, 0]), float(rows[-1, 0]), names, rows, box=box)


class SampleArchive:
    """The pass over the ring, from the archive's task or from a run's start or stop, one at a
    time (the ring's read position is shared). Both run :meth:`flush` on a worker thread; its
    read of the ring hops to the event loop, where the telemetry task attaches and re-attaches
    the reader, so that a worker's restart never closes it under this read. ``box_id``: the
    station's box whose ring this archives ("A" for a one-box setup)."""

    def __init__(self, hub: TelemetryHub, make_session: sessionmaker, archive_rate_hz: float, *,
                 box_id: str = "A"):
        self.box_id = check_box(box_id)
        self.hub = hub
        self.make_session = make_session
        self.archive_rate_hz = archive_rate_hz
        self._index: int | None = None       # the ring position read up to; None: start from now
        self._lock = threading.Lock()

    def flush(self) -> int:
        """Store the samples the ring gained since the last pass in the open run; how many rows.
        Call it from a worker thread of the event loop (``run_in_threadpool``, a sync route)."""
        with self._lock:
            taken = anyio.from_thread.run_sync(self._take)
            if taken is None:
                return 0
            store_chunk(self.make_session, *taken, box=self.box_id)
            return len(taken[1])

    def _take(self) -> tuple[list[str], np.ndarray] | None:
        """On the event loop: the new ring rows, decimated, with their column names; None if none."""
        reader = self.hub.reader()
        if reader is None:
            self._index = None
            return None
        if self._index is None or self._index > reader.write_index:
            self._index = reader.write_index          # a new worker: start from now
            return None
        batch = reader.samples_since(self._index)
        self._index = batch.next_index
        if len(batch.rows) == 0:
            return None
        latest = self.hub.latest
        tick_s = float(latest["period_s"]) if latest and latest["period_s"] > 0 else DEFAULT_TICK_S
        stride = max(1, round(1.0 / (tick_s * self.archive_rate_hz)))
        columns = reader.unpack(batch.rows)
        keep = on_stride(columns["time"], tick_s, stride)
        if not keep.any():
            return None
        names, rows = chunk_columns(columns, reader.ring_signals(), keep)
        rows[:, 0] = ticks_of(rows[:, 0], tick_s) * tick_s          # the ticks' times
        return names, rows


async def run_archive(archive: SampleArchive) -> None:
    """Archive forever (cancel to stop): a pass every :data:`PERIOD_S`."""
    while True:
        await asyncio.sleep(PERIOD_S)
        await run_in_threadpool(archive.flush)
