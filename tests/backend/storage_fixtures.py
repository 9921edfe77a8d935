"""Helpers for the storage tests: migrated databases and journal entries like the worker's."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np

from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from database_choice import fresh_url
from control_worker.control.mixed_mode import ControlMode, MixedStepResult
from control_worker.control.step_runner import StepResult
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.worker.clock import TimingStats
from control_worker.worker.service import Worker

ADMIN_PASSWORD = "admin-password-1"
OPERATOR_PASSWORD = "operator-password-1"
VIEWER_PASSWORD = "viewer-password-1"


def migrated(path) -> str:
    """The URL of a fresh database upgraded to head: a SQLite file at ``path``, or a new
    PostgreSQL database (:mod:`database_choice`)."""
    url = fresh_url(path)
    upgrade_to_head(url)
    return url


def open_session(url: str):
    """A session on ``url`` and its engine (dispose the engine when done)."""
    engine = make_engine(url)
    return make_sessionmaker(engine)(), engine


class _RecordingWorker(SimpleNamespace):
    """What ``Worker._record`` reads of its worker (a runner with kinematics and a clock,
    the loop's timing) and a journaler that keeps what it is given: the record is made by
    the worker's own method, so a field added or renamed there reaches the storage tests."""

    def __init__(self, time_s: float):
        timing = TimingStats(history=1)
        timing.record(1e-3, 2e-4, 1e-5, 1e-3, False)
        records: list[dict] = []
        super().__init__(runner=SimpleNamespace(kinematics=Kinematics(preset("fifth-scale-left")), time_s=time_s),
                         timing=timing, records=records, _journaler=SimpleNamespace(put=records.append),
                         _record_wall_from=time.monotonic())


def worker_record(result, time_s: float) -> dict:
    """The journal record ``Worker._record`` makes of ``result`` at worker time ``time_s`` (s)."""
    worker = _RecordingWorker(time_s)
    Worker._record(worker, result, {})
    (record,) = worker.records
    record["wall_s"] = 0.1          # read off the wall clock: fixed, so an entry is the same each time it is made
    return record


def journal_entry(seq: int, kind: str = "step", step: int | None = None) -> dict:
    """A journal entry as the worker sends it: the record ``Worker._record`` makes of a step."""
    rng = np.random.default_rng(seq)
    step = seq if step is None else step
    pose, loads = rng.normal(0, 1e-3, 6), rng.normal(0, 1e3, 6)
    ramp = StepResult(step=step, target=pose, target_strokes=pose * 2, measured=pose + 1e-6,
                      loads=loads, strokes=pose * 2 + 1e-6, forces=loads / 2, commands=pose * 2 - 1e-6,
                      iterations=seq % 4, converged=True, convergence_time_s=0.5, duration_s=2.0)
    if kind == "step":
        result = ramp
    else:
        modes = (ControlMode.DISPLACEMENT,) * 2 + (ControlMode.LOAD,) + (ControlMode.DISPLACEMENT,) * 3
        target = pose.copy()
        target[2] = -5e3
        result = MixedStepResult(step=step, target=target, modes=modes, command=pose, measured=pose + 1e-6,
                                 loads=loads, iterations=3, converged=False, stiffness=np.eye(6) * 1e7,
                                 broyden_updates=3, ramps=[ramp])
    record = worker_record(result, time_s=10.0 * seq)
    assert record["kind"] == kind
    return {"seq": seq, "time": 1.7e9 + seq, "record": record}
