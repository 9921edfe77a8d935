"""The continuous archive: new ring samples, decimated, stored in the open run once a second.

The worker's sample ring (shared memory) holds the last seconds at the loop
rate; every :data:`PERIOD_S` the samples written since the last pass are
decimated by a stride to ``archive_rate_hz`` and appended to the open run as
one chunk (:func:`backend.services.samples.append_chunk`). Without an open run
nothing is kept.
"""

from __future__ import annotations

import asyncio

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


async def run_archive(hub: TelemetryHub, make_session: sessionmaker, archive_rate_hz: float) -> None:
    """Archive forever (cancel to stop), at ``archive_rate_hz`` (Hz) per signal."""
    index = None
    while True:
        await asyncio.sleep(PERIOD_S)
        reader = hub.reader()
        if reader is None:
            index = None
            continue
        if index is None or index > reader.write_index:
            index = reader.write_index          # a new worker: start from now
            continue
        batch = reader.samples_since(index)
        index = batch.next_index
        if len(batch.rows) == 0:
            continue
        tick_s = float(hub.latest["period_s"]) if hub.latest and hub.latest["period_s"] > 0 else DEFAULT_TICK_S
        stride = max(1, round(1.0 / (tick_s * archive_rate_hz)))
        names, rows = chunk_columns(reader.unpack(batch.rows), reader.ring_signals(), stride)
        await run_in_threadpool(store_chunk, make_session, names, rows)
