from __future__ import annotations

from fastapi import APIRouter, Query, Request
from pydantic import AwareDatetime

from backend.api.deps import SessionDep, ViewerUser
from backend.api.schemas import MAX_ID, EventPublic
from backend.services import audit
from backend.services.paging import MAX_PAGE

router = APIRouter(prefix="/api/events", tags=["events"])


@router.get("", response_model=list[EventPublic])
def list_events(request: Request, session: SessionDep, user: ViewerUser,
                since: AwareDatetime | None = Query(None, description="with a time zone, e.g. ...Z"),
                kind: str | None = Query(None, max_length=audit.MAX_KIND_LENGTH),
                run_id: int | None = Query(None, ge=0, le=MAX_ID),
                offset: int = Query(0, ge=0, le=MAX_ID), limit: int = Query(100, ge=1, le=MAX_PAGE)):
    """The audit log, newest first, as the reader's role may read it.

    - admin: every event, as recorded;
    - operator: every kind but ``login-failed`` (the usernames typed at failed
      logins), and no addresses;
    - viewer, a guest too: the test's own events only (commands, runs, control,
      configurations, settings and limits, calibrations, hybrid runs, remote
      control), no logins, accounts or invitations, and no addresses.

    An address (a guest's, a remote client's) is left out of the data and replaced
    in the message (:func:`backend.services.audit.as_read_by`). ``kind``, the paging
    and ``since`` apply to what the role reads. The e-stop path's audits still being
    written are waited for first (at most :data:`backend.api.estop.AUDIT_WAIT_S`), so
    a read after an e-stop's answer finds its event.
    """
    request.app.state.estop_path.settle()
    events = audit.list_events(session, since=since, kind=kind, run_id=run_id, offset=offset, limit=limit,
                               role=user.role)
    return [audit.as_read_by(event, user.role) for event in events]
