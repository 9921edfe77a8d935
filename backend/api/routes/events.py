from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Query

from backend.api.deps import SessionDep, ViewerUser
from backend.api.schemas import EventPublic
from backend.services import audit

router = APIRouter(prefix="/api/events", tags=["events"])


@router.get("", response_model=list[EventPublic])
def list_events(session: SessionDep, user: ViewerUser, since: datetime | None = None,
                kind: str | None = None, run_id: int | None = None,
                offset: int = Query(0, ge=0), limit: int = Query(100, ge=1, le=1000)):
    """The audit log, newest first."""
    return audit.list_events(session, since=since, kind=kind, run_id=run_id, offset=offset, limit=limit)
