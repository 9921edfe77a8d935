from __future__ import annotations

from fastapi import APIRouter, Query
from pydantic import AwareDatetime

from backend.api.deps import SessionDep, ViewerUser
from backend.api.schemas import MAX_ID, EventPublic
from backend.services import audit
from backend.services.paging import MAX_PAGE

router = APIRouter(prefix="/api/events", tags=["events"])


@router.get("", response_model=list[EventPublic])
def list_events(session: SessionDep, user: ViewerUser,
                since: AwareDatetime | None = Query(None, description="with a time zone, e.g. ...Z"),
                kind: str | None = Query(None, max_length=audit.MAX_KIND_LENGTH),
                run_id: int | None = Query(None, ge=0, le=MAX_ID),
                offset: int = Query(0, ge=0, le=MAX_ID), limit: int = Query(100, ge=1, le=MAX_PAGE)):
    """The audit log, newest first."""
    return audit.list_events(session, since=since, kind=kind, run_id=run_id, offset=offset, limit=limit)
