"""``GET /api/watchers`` (operators and admins): who is watching, user or invitation, since when.

Viewers see only the count the telemetry carries (``watchers``), not who the others are.
"""

from __future__ import annotations

from datetime import datetime

from fastapi import APIRouter, Request
from pydantic import BaseModel

from backend.api.deps import OperatorUser

router = APIRouter(prefix="/api/watchers", tags=["watchers"])


class WatcherPublic(BaseModel):
    who: str
    kind: str
    invitation_id: int | None
    since: datetime


@router.get("", response_model=list[WatcherPublic])
def list_watchers(request: Request, user: OperatorUser):
    return request.app.state.watchers.listing()
