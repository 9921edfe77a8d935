"""The continuous archive: new ring samples, decimated, stored in the open run once a second.

The worker's sample ring (shared memory) holds the last seconds at the loop
rate; every :data:`PERIOD_S` the samples written since the last pass are
decimated by a stride to ``archive_rate_hz`` and appended to the open run as
one chunk (:func:`backend.services.samples.append_chunk`). Without an open run
nothing is kept. A run's start, stop and reopening flush the archive first
(:meth:`SampleArchive.flush`), so the samples up to that moment go to the run
that was open while they were taken: a run shorter than a pass keeps its data.
"""

from __future__ import annotations

import asyncio
import threading

import anyio.from_thread
import numpy as np
from sqlalchemy.orm import sessionmaker
from starlette.concurrency import run_in_threadpool

from backend.runtime.telemetry import TelemetryHub
from backend.services import runs, samples
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES

PERIOD_S = 1.0
DEFAULT_TICK_S = 1e-3        # the loop period assumed before the worker has published one
RING_COLUMNS = {"stroke": ACTUATOR_NAMES, "force": ACTUATOR_NAMES, "actuator_command": ACTUATOR_NAMES,
                "measured_displacement": DOF_NAMES, "measured_load": ("Fx", "Fy", "Fz", "Mx", "My", "Mz")}


def chunk_columns(columns: dict[str, np.ndarray], signals, stride: int) -> tuple[list[str], np.ndarray]:
    """Every ``stride``-th ring row as one 2-D block and its column names (``stroke.X1``, ...)."""
    names, blocks = [], []
    for name in signals:
        values = columns[name][::stride]
        if values.ndim == 1:
            names.append(name)
            blocks.append(values[:, None])
        else:
            flat = values.reshape(len(values), -1)
            labels = RING_COLUMNS.get(name, [str(i) for i in range(flat.shape[1])])
            names += [f"{name}.{label}" for label in labels]
            blocks.append(flat)
    return names, np.hstack(blocks)


def store_chunk(make_session: sessionmaker, names: list[str], rows: np.ndarray) -> None:
    """Append ``rows`` (first column: the controller's time in s) to the open run, if there
    is one, on the run's time axis (its ``time_offset_s`` added)."""
    with make_session() as session:
        run = runs.open_run(session)
        if run is not None and len(rows):
            rows = np.array(rows, dtype=np.float64)
            rows[:, 0] += run.time_offset_s
            samples.append_chunk(session, run.id, float(rows[0, 0]), float(rows[-1, 0]), names, rows)


class SampleArchive:
    """The pass over the ring, from the archive's task or from a run's start or stop, one at a
    time (the ring's read position is shared). Both run :meth:`flush` on a worker thread; its
    read of the ring hops to the event loop, where the telemetry task attaches and re-attaches
    the reader, so that a worker's restart never closes it under this read."""

    def __init__(self, hub: TelemetryHub, make_session: sessionmaker, archive_rate_hz: float):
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
            store_chunk(self.make_session, *taken)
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
        return chunk_columns(reader.unpack(batch.rows), reader.ring_signals(), stride)


async def run_archive(archive: SampleArchive) -> None:
    """Archive forever (cancel to stop): a pass every :data:`PERIOD_S`."""
    while True:
        await asyncio.sleep(PERIOD_S)
        await run_in_threadpool(archive.flush)
