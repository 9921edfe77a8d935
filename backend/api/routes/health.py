from __future__ import annotations

import time
import uuid
from datetime import UTC, datetime

from fastapi import APIRouter, Request
from sqlalchemy import select, text

from backend.db.models import Run
from backend.runtime import disk_space
from backend.services.runs import IMPLICIT_RUN_NAME

router = APIRouter(prefix="/api", tags=["health"])
# This backend process: a page that sees another id after a reconnection knows the backend
# restarted (the dashboard's restart banner, frontend/js/core/restart_banner.js).
BOOT_ID = uuid.uuid4().hex
BOOTED_AT = time.time()


@router.get("/health")
def health(request: Request) -> dict:
    """The state of the worker, the gateway, the database, the background tasks and the
    data folder's disk, and which backend and worker processes run since when (``boot``:
    a page tells a restart by them); no login needed.

    ``status`` is "ok" when the worker is connected, the database answers, every
    background task is running, the disk space is not low and, with remote control
    enabled, the gateway runs; "degraded" otherwise.
    """
    state = request.app.state
    try:
        with state.sessionmaker() as session:
            session.execute(text("SELECT 1"))
        database = "ok"
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        database = f"error: {exc}"
    disk = disk_space.measure(state.settings)
    gateway = _gateway(state)
    # A gateway that is down matters once remote control is enabled (someone relies on it).
    gateway_down = gateway.get("remote_control", False) and gateway["state"] != "running"
    boxes = _boxes(state)
    healthy = (database == "ok" and state.bridge.connected and state.background.healthy and not disk.low
               and not gateway_down and all(box["connected"] for box in boxes.values()))
    return {
        "status": "ok" if healthy else "degraded",
        "worker": {"process": state.supervisor.state if state.supervisor else "external",
                   "connected": state.bridge.connected,
                   "restarts": state.supervisor.restarts if state.supervisor else 0,
                   "last_error": state.supervisor.last_error if state.supervisor else None},
        "boxes": boxes,
        "gateway": gateway,
        "database": database,
        "tasks": state.background.report(),
        "disk": disk.report(),
        "boot": _boot(state),
    }


def _boxes(state) -> dict:
    """Each box of a station of several besides A (A is ``worker``): its worker's process and
    connection; empty for a station of one."""
    station = getattr(state, "station", None)
    if station is None or not station.several:
        return {}
    return {box.id: {"process": box.supervisor.state if box.supervisor else "external",
                     "connected": bool(box.bridge is not None and box.bridge.connected),
                     "restarts": box.supervisor.restarts if box.supervisor else 0,
                     "last_error": box.supervisor.last_error if box.supervisor else None}
            for box in station.boxes.values() if box.id != "A"}


def _when(epoch_s: float | None) -> dict:
    if epoch_s is None:
        return {"started_at": None, "uptime_s": None}
    return {"started_at": datetime.fromtimestamp(epoch_s, UTC).isoformat(),
            "uptime_s": round(max(0.0, time.time() - epoch_s), 3)}


def _boot(state) -> dict:
    """Which backend and worker processes run, since when, and the runs this backend's start
    closed as interrupted (by id: their names need a login).

    The worker's start time is known for one the supervisor spawned; an adopted worker (it
    kept the box through a backend restart) or an external one has none.
    """
    supervisor = state.supervisor
    worker = {"pid": supervisor.pid if supervisor else None,
              "adopted": bool(supervisor and supervisor.adopted_pid is not None),
              **_when(supervisor.started_at if supervisor else None)}
    booted = datetime.fromtimestamp(BOOTED_AT, UTC)
    try:
        with state.sessionmaker() as session:
            interrupted = list(session.scalars(
                select(Run.id).where(Run.exit_status == "interrupted", Run.stopped_at >= booted,
                                     Run.specimen_name.is_distinct_from(IMPLICIT_RUN_NAME))
                .order_by(Run.id)))
    except Exception:  # noqa: BLE001 - the database's state is reported above
        interrupted = []
    return {"backend": {"id": BOOT_ID, **_when(BOOTED_AT)}, "worker": worker, "interrupted_runs": interrupted}


def _gateway(state) -> dict:
    """The gateway process (when ``serve`` started one), remote control and the open sessions."""
    supervisor = getattr(state, "gateway_supervisor", None)
    if supervisor is None:
        return {"state": "not-configured", "port": state.settings.gateway_port}
    return {"state": supervisor.state, "pid": supervisor.pid, "port": state.settings.gateway_port,
            "openfresco_port": state.settings.openfresco_port, "restarts": supervisor.restarts,
            "last_error": supervisor.last_error, **state.remote_control.report()}
