"""The FastAPI application and its lifespan.

Start-up: data folder, migrations to head, the first admin, runs left open by a
previous backend marked interrupted, the worker started (or an external one
used), the bridge (heartbeats, steps → database → ack), the telemetry hub and
the continuous archive. Shut-down in reverse.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import numpy as np
from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from backend.api import websockets
from backend.api.routes import (auth, commands, configurations, control, events, health, runs,
                                settings as settings_routes, users)
from backend.core.config import Settings
from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.runtime.bridge import WorkerBridge
from backend.runtime.supervisor import WorkerSupervisor
from backend.runtime.telemetry import TelemetryHub
from backend.services import audit as audit_service
from backend.services import control as control_service
from backend.services import runs as run_service
from backend.services import samples as sample_service
from backend.services import steps as step_service
from backend.services import users as user_service
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)
IMPLICIT_RUN_NAME = "(steps outside a run)"
_RING_COLUMNS = {"stroke": ACTUATOR_NAMES, "force": ACTUATOR_NAMES, "actuator_command": ACTUATOR_NAMES,
                 "measured_displacement": DOF_NAMES, "measured_load": ("Fx", "Fy", "Fz", "Mx", "My", "Mz")}


class _State:
    """What the routes need, on ``app.state``."""

    def __init__(self, app: FastAPI, settings: Settings, start_worker: bool):
        self.app = app
        self.settings = settings
        self.start_worker = start_worker
        self.first_admin_password: str | None = None

    def close_implicit_run(self, session) -> None:
        """An explicit run supersedes the run that caught steps outside any run."""
        run = run_service.open_run(session)
        if run is not None and run.specimen_name == IMPLICIT_RUN_NAME:
            run_service.stop_run(session, "success", "superseded by an explicit run")

    def store_step(self, entry: dict) -> None:
        """Bridge callback: a journal entry into the open run (an implicit one if none)."""
        with self.app.state.sessionmaker() as session:
            run = run_service.open_run(session)
            if run is None:
                operator = control_service.holder(session) or next(
                    u for u in user_service.list_users(session) if u.role == "admin")
                run = run_service.start_run(session, operator, self.app.state.worker_config.model_dump(mode="json"),
                                            "steps that arrived while no run was open",
                                            specimen_name=IMPLICIT_RUN_NAME)
            try:
                step_service.store_journal_entry(session, run.id, entry)
            except step_service.InvalidJournalEntry as exc:
                # Stored nowhere else: kept in the audit log, and acknowledged so it
                # does not come back forever.
                session.rollback()
                audit_service.record(session, "journal-rejected", f"journal entry {entry.get('seq')}: {exc}",
                                     run=run, data={"entry": entry})


def _load_worker_config(settings: Settings) -> WorkerConfig:
    path = settings.worker_config_path
    if path.exists():
        return WorkerConfig.load(path)
    config = WorkerConfig()
    path.write_text(config.model_dump_json(indent=2))
    return config


async def _archive(app: FastAPI) -> None:
    """Every second: the new ring samples, decimated to ``archive_rate_hz``, into the open run."""
    state, hub = app.state, app.state.telemetry
    index = None
    while True:
        await asyncio.sleep(1.0)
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
        columns = reader.unpack(batch.rows)
        period = float(hub.latest["period_s"]) if hub.latest and hub.latest["period_s"] > 0 else 1e-3
        stride = max(1, round(1.0 / (period * state.settings.archive_rate_hz)))
        names, blocks = [], []
        for name in reader.ring_signals():
            values = columns[name][::stride]
            if values.ndim == 1:
                names.append(name)
                blocks.append(values[:, None])
            else:
                flat = values.reshape(len(values), -1)
                labels = _RING_COLUMNS.get(name, [str(i) for i in range(flat.shape[1])])
                names += [f"{name}.{label}" for label in labels]
                blocks.append(flat)
        rows = np.hstack(blocks)
        await run_in_threadpool(_store_chunk, app, names, rows)


def _store_chunk(app: FastAPI, names: list[str], rows: np.ndarray) -> None:
    with app.state.sessionmaker() as session:
        run = run_service.open_run(session)
        if run is not None and len(rows):
            sample_service.append_chunk(session, run.id, float(rows[0, 0]), float(rows[-1, 0]), names, rows)


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    state: _State = app.state.runtime
    settings = state.settings
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    await run_in_threadpool(upgrade_to_head, settings.database_url)
    engine = make_engine(settings.database_url)
    app.state.sessionmaker = make_sessionmaker(engine)
    with app.state.sessionmaker() as session:
        state.first_admin_password = user_service.ensure_first_admin(session, settings.admin_password)
    if state.first_admin_password:
        print(f"first start: user 'admin' created with password {state.first_admin_password}", flush=True)
    app.state.worker_config = _load_worker_config(settings)
    app.state.supervisor = WorkerSupervisor(settings) if state.start_worker else None
    adopted = app.state.supervisor.start() if app.state.supervisor is not None else True
    if not adopted:
        # A new worker: whatever run was open cannot continue. An adopted worker
        # kept the box holding, so its run goes on (and its steps are redelivered).
        with app.state.sessionmaker() as session:
            interrupted = run_service.interrupt_open_runs(session)
        if interrupted:
            log.warning("%d run(s) left open by the last backend marked interrupted", interrupted)
    app.state.bridge = WorkerBridge(settings.socket_path, state.store_step,
                                    heartbeat_period_s=settings.heartbeat_period_s)
    app.state.bridge.start()
    app.state.telemetry = TelemetryHub(settings.shm_name)
    tasks = [asyncio.create_task(app.state.telemetry.run()), asyncio.create_task(_archive(app))]
    try:
        yield
    finally:
        for task in tasks:
            task.cancel()
        app.state.bridge.stop()
        if app.state.supervisor is not None:
            app.state.supervisor.stop()
        app.state.telemetry.close()
        engine.dispose()


def create_app(settings: Settings, start_worker: bool = True) -> FastAPI:
    """The application; ``start_worker=False`` uses a worker someone else runs."""
    app = FastAPI(title="LBCB Operation Manager", version="0.1.0", lifespan=lifespan,
                  description="Digital controller and operator workstation for LBCB test rigs.")
    app.state.runtime = _State(app, settings, start_worker)
    app.state.settings = settings
    for module in (health, auth, users, control, settings_routes, configurations, runs, events, commands):
        app.include_router(module.router)
    app.include_router(websockets.router)
    return app
