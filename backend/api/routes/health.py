from __future__ import annotations

from fastapi import APIRouter, Request
from sqlalchemy import text

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health")
def health(request: Request) -> dict:
    """The state of the worker, the gateway and the database; no login needed."""
    state = request.app.state
    try:
        with state.sessionmaker() as session:
            session.execute(text("SELECT 1"))
        database = "ok"
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        database = f"error: {exc}"
    return {
        "status": "ok" if database == "ok" and state.bridge.connected else "degraded",
        "worker": {"process": state.supervisor.state if state.supervisor else "external",
                   "connected": state.bridge.connected,
                   "restarts": state.supervisor.restarts if state.supervisor else 0},
        "gateway": {"state": "not-configured", "port": state.settings.gateway_port},
        "database": database,
    }
