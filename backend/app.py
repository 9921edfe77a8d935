"""The FastAPI application and its lifespan.

Start-up: data folder, the database checked (``PRAGMA quick_check``: a damaged
file stops the start before any process is spawned) and made owner-only,
migrations to head, the first admin, the worker started (or an external one
used), runs left open by a previous backend marked interrupted (and hybrid runs
it left running), the bridge (heartbeats, steps → database → ack), the telemetry
hub, the 3D view (viser on 127.0.0.1, :mod:`backend.viser_view`), the supervised
background tasks (telemetry reader, archive, session purge, control watch, disk-space watch;
see :mod:`backend.runtime.tasks`), and the hybrid-run engine
(:mod:`backend.services.hybrid_runs`). Shut-down in reverse, and a start that
fails half-way stops what it had started.
"""

from __future__ import annotations

import contextlib
import logging
import secrets

from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool

from backend.api import errors, estop, token_redaction, websockets
from backend.api.body_limit import BodyLimit
from backend.api.estop import EstopPath
from backend.api.routes import (auth, calibration, commands, configurations, control, events, frontend, health,
                                runs, settings as settings_routes, users)
from backend.api.routes import gateway as gateway_routes
from backend.api.routes import station as station_routes
from backend.api.routes import hybrid as hybrid_routes
from backend.api.routes import invitation_links
from backend.api.routes import invitations as invitation_routes
from backend.api.routes import watchers as watcher_routes
from backend.api.security import HttpSecurityMiddleware
from backend.core.config import Settings
from backend.core.login_throttle import LoginThrottle
from backend.db.session import (check_database, check_postgres, make_engine, make_sessionmaker,
                                restrict_database_files, upgrade_to_head)
from backend.gateway.process import GatewaySupervisor
from backend.runtime import disk_space
from backend.runtime.archive import SampleArchive, run_archive
from backend.runtime.bridge import WorkerBridge
from backend.runtime.commit_writer import CommitWriter
from backend.runtime.control_watch import ControlWatch
from backend.runtime.gateway_link import GatewayLink
from backend.runtime.session_purge import purge_sessions
from backend.runtime.station import Station, check_runnable, read_station
from backend.runtime.step_store import StepStore
from backend.runtime.supervisor import WorkerSupervisor
from backend.runtime.tasks import BackgroundTasks
from backend.runtime.telemetry import TelemetryHub
from backend.runtime.watchers import Watchers
from backend.services import activities, hybrid_archive
from backend.services.control_handover import Handover
from backend.services import runs as run_service
from backend.services import users as user_service
from backend.services import worker_settings
from backend.services.hybrid_local_site import backend_site_factory
from backend.services.hybrid_runs import HybridRunEngine
from backend.services.remote_control import RemoteControl
from backend.services.station_steps import StationSteps
from backend.services.remote_control import withdraw as remote_withdraw
from backend.viser_view import routes as viser_routes
from backend.viser_view.service import ViserView

log = logging.getLogger(__name__)


class _State:
    """What the lifespan needs, on ``app.state.runtime``."""

    def __init__(self, settings: Settings, start_worker: bool):
        self.settings = settings
        self.start_worker = start_worker
        self.first_admin_password: str | None = None


@contextlib.asynccontextmanager
async def lifespan(app: FastAPI):
    state: _State = app.state.runtime
    settings = state.settings
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    # Before anything is spawned: a damaged or unready database stops the start with nothing
    # to clean up. A SQLite file is this station's own: checked, made private, migrated. A
    # lab's PostgreSQL is shared: checked reachable and migrated, never migrated here.
    if settings.uses_sqlite:
        await run_in_threadpool(check_database, settings.database_path)
        restrict_database_files(settings.database_path)
        await run_in_threadpool(upgrade_to_head, settings.database_url)
    else:
        await run_in_threadpool(check_postgres, settings.database_url)
    # Everything started is stopped in reverse order, on shut-down and on a failed start alike.
    async with contextlib.AsyncExitStack() as started:
        engine = make_engine(settings.database_url)
        started.callback(engine.dispose)
        app.state.sessionmaker = make_sessionmaker(engine, settings.station_name)
        with app.state.sessionmaker() as session:
            state.first_admin_password = user_service.ensure_first_admin(session, settings.admin_password)
        if state.first_admin_password:
            print(f"first start: user 'admin' created with password {state.first_admin_password}", flush=True)
        # The station (backend.runtime.station): box A is today's one box; B and C, when the
        # station has them, each their own worker, bridge, telemetry and archive.
        station_config = read_station(settings)
        check_runnable(station_config, settings.worker_clock)
        app.state.worker_config = station_config.box("A").worker
        app.state.station = station = Station(station_config, settings, app.state)
        if station.several:
            station.open_link()         # the epoch every box ticks from, the hold word
            started.callback(lambda: station.close_link(unlink=state.start_worker))
            if state.start_worker and settings.worker_clock == "realtime":
                station.start_plant()   # every box's plant, one process; the workers attach to it
                started.callback(station.stop_plant)
        app.state.supervisor = (WorkerSupervisor(settings, station.box("A").paths, station.station_args("A"))
                                if state.start_worker else None)
        adopted = True
        if app.state.supervisor is not None:
            started.callback(lambda: app.state.supervisor.stop(include_plant=not station.several))
            adopted = app.state.supervisor.start()
        for box in list(station.boxes.values())[1:]:
            box.supervisor = (WorkerSupervisor(settings, box.paths, station.station_args(box.id))
                              if state.start_worker else None)
            if box.supervisor is not None:
                started.callback(lambda box=box: box.supervisor.stop(include_plant=False))
                adopted = box.supervisor.start() and adopted
        if not adopted:
            # A new worker: whatever run was open cannot continue. An adopted worker
            # kept the box holding, so its run goes on (and its steps are redelivered).
            with app.state.sessionmaker() as session:
                activities.interrupt_running(session)
                interrupted = run_service.interrupt_open_runs(session)
            if interrupted:
                log.warning("%d run(s) left open by the last backend marked interrupted", interrupted)
        with app.state.sessionmaker() as session:
            interrupted = hybrid_archive.interrupt_running(session)
        if interrupted:
            log.warning("%d hybrid run(s) left running by the last backend marked interrupted", interrupted)
        # One writer for the step path's commits: journal entries and remote steps' audit rows.
        app.state.commit_writer = CommitWriter(app.state.sessionmaker)
        started.callback(app.state.commit_writer.stop)
        for box in station.boxes.values():
            _start_box_path(app, started, box)
        app.state.estop_path = EstopPath(app.state)        # e-stop's own threads: backend.api.estop
        started.callback(app.state.estop_path.close)
        app.state.station_steps = StationSteps(app.state)   # several boxes ramped together
        started.callback(app.state.station_steps.close)
        for box in station.boxes.values():
            box.telemetry = TelemetryHub(box.paths.shm_name)
            started.callback(box.telemetry.close)
        # The 3D view: viser on 127.0.0.1, its scene moved from the telemetry (backend.viser_view).
        app.state.viser_view = ViserView(settings.viser_port, lambda: app.state.worker_config,
                                         lambda: app.state.telemetry.latest, station=lambda: app.state.station)
        started.callback(app.state.viser_view.stop)
        app.state.viser_view.start()
        background = app.state.background = BackgroundTasks()
        started.push_async_callback(background.stop)
        for box in station.boxes.values():
            suffix = "" if box.id == "A" else f"-{box.id}"
            background.start(f"telemetry{suffix}", box.telemetry.run)
            box.archive = SampleArchive(box.telemetry, app.state.sessionmaker, settings.archive_rate_hz,
                                        **_box_keyword(box))
            background.start(f"archive{suffix}", lambda box=box: run_archive(box.archive))
        background.start("session-purge", lambda: purge_sessions(app.state.sessionmaker, settings))
        background.start("control-watch", ControlWatch(app).run)     # a holder who left: hold, release
        background.start("disk-space", lambda: disk_space.watch(settings))
        # Hybrid runs (backend.services.hybrid_runs): stopped first, while the bridge and the
        # telemetry that a step on the box needs are still there.
        app.state.hybrid_runs = HybridRunEngine(app.state.sessionmaker,
                                                lambda withdrawn: backend_site_factory(app.state, withdrawn))
        started.callback(app.state.hybrid_runs.stop)
        # The tele-operation gateway, its own process (backend.gateway.process), when asked for,
        # reaching this backend by its link (backend.runtime.gateway_link), once all it calls on is up.
        app.state.gateway_supervisor = None
        if state.gateway is not None:
            link = GatewayLink(app.state, app.state.remote_control.token)
            started.callback(link.stop)
            link.start()
            app.state.gateway_supervisor = GatewaySupervisor(
                GatewaySupervisor.command_for(link.path, **state.gateway),
                app.state.remote_control.token, settings.data_dir / "gateway.log")
            started.callback(app.state.gateway_supervisor.stop)
            app.state.gateway_supervisor.start()
        yield


def _other_boxes(app: FastAPI) -> dict:
    """The bridges of the station's boxes besides A (which every one-box path holds)."""
    station = getattr(app.state, "station", None)
    if station is None:
        return {}
    return {box.id: box.bridge for box in station.boxes.values() if box.id != "A" and box.bridge is not None}


def _box_keyword(box) -> dict:
    """The box a step store or an archive tags its rows with (box A: the one-box default)."""
    return {} if box.id == "A" else {"box_id": box.id}


def _start_box_path(app: FastAPI, started: contextlib.AsyncExitStack, box) -> None:
    """A box's step path: its step store (journaled steps into the open run) and its bridge."""
    settings = app.state.settings
    box.step_store = store_step = StepStore(
        app.state.commit_writer, lambda: box.worker_config.model_dump(mode="json"),
        app.state.remote_control.journal_linger_s,
        clock=lambda: box.bridge.call("status", timeout_s=2.0)["time"], **_box_keyword(box))
    box.bridge = WorkerBridge(box.paths.socket_path, store_step,
                              heartbeat_period_s=settings.heartbeat_period_s, notify=store_step.plan_event)
    started.callback(box.bridge.stop)
    box.bridge.start()


def create_app(settings: Settings, start_worker: bool = True, gateway: dict | None = None,
               remote_control: bool = False) -> FastAPI:
    """The application; ``start_worker=False`` uses a worker someone else runs.

    ``gateway``: start the gateway process with these keyword arguments of
    ``GatewaySupervisor.command_for`` (host, gateway_port, openfresco_port,
    openfresco_map); None, the default, starts none. ``remote_control``: remote
    control enabled from the start (``lbcb-om serve --remote-control``).
    """
    app = FastAPI(title="LBCB Operation Manager", version="0.1.0", lifespan=lifespan,
                  description="Digital controller and operator workstation for LBCB test rigs.")
    app.state.runtime = _State(settings, start_worker)
    app.state.runtime.gateway = gateway
    app.state.remote_control = RemoteControl(enabled=remote_control, token=secrets.token_urlsafe(32))
    app.state.settings = settings
    app.state.watchers = Watchers()     # who has a telemetry socket open (backend.runtime.watchers)
    # requests for control and notices; a change of holder also switches remote control off
    app.state.handover = Handover(settings.control_request_timeout_s,
                                  on_hold=lambda why: remote_withdraw(app.state, why),
                                  other_boxes=lambda: _other_boxes(app))
    # estop before commands: POST /api/commands/estop takes its own path (backend.api.estop)
    app.include_router(estop.station_router)    # before the station's /api/boxes/{box}/commands/{method}
    for module in (health, auth, users, control, settings_routes, configurations, runs, events, calibration,
                   estop, commands, gateway_routes, hybrid_routes, invitation_routes, invitation_links,
                   watcher_routes, station_routes):
        app.include_router(module.router)
    app.include_router(websockets.router)
    app.include_router(viser_routes.router)     # /viser/ and the /viser websocket, behind the login
    frontend.install(app)               # the dashboard at /, after every API route
    token_redaction.install()
    errors.install(app)
    app.state.login_throttle = LoginThrottle()
    app.add_middleware(BodyLimit)       # 64 KiB bodies and websocket messages
    # Added last, so outermost: its headers go on every response, refusals of other middleware too.
    app.add_middleware(HttpSecurityMiddleware, allowed_origins=settings.allowed_origins)
    return app
