from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import text

from backend.runtime import disk_space

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health")
def health(request: Request) -> dict:
    """The state of the worker, the gateway, the database, the background tasks and the
    data folder's disk; no login needed.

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
    healthy = (database == "ok" and state.bridge.connected and state.background.healthy and not disk.low
               and not gateway_down)
    return {
        "status": "ok" if healthy else "degraded",
        "worker": {"process": state.supervisor.state if state.supervisor else "external",
                   "connected": state.bridge.connected,
                   "restarts": state.supervisor.restarts if state.supervisor else 0,
                   "last_error": state.supervisor.last_error if state.supervisor else None},
        "gateway": gateway,
        "database": database,
        "tasks": state.background.report(),
        "disk": disk.report(),
    }


def _gateway(state) -> dict:
    """The gateway process (when ``serve`` started one), remote control and the open sessions."""
    supervisor = getattr(state, "gateway_supervisor", None)
    if supervisor is None:
        return {"state": "not-configured", "port": state.settings.gateway_port}
    return {"state": supervisor.state, "pid": supervisor.pid, "port": state.settings.gateway_port,
            "openfresco_port": state.settings.openfresco_port, "restarts": supervisor.restarts,
            "last_error": supervisor.last_error, **state.remote_control.report()}
