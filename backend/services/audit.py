"""The audit log: every state change, who made it, and in which run (DESIGN §9).

Kinds in use: ``login``, ``login-failed``, ``logout``, ``user-create``,
``user-change``, ``control-claim``, ``control-takeover``, ``control-release``,
``configuration-save``, ``run-start``, ``run-stop``, ``run-interrupted``, and
for the API layer ``limit-trip``, ``mode-change``, ``setting-change``,
``command``. A kind is at most 32 characters.

What a request can put in an event is bounded, so that no client can grow the
log by more than a few KiB per event: the message and every string inside
``data`` are cut to :data:`MAX_TEXT_CHARS` characters (marked with "…"), and a
``data`` whose JSON is still above :data:`MAX_DATA_BYTES` is replaced by
``{"truncated": true, "preview": <its first characters>}``.
"""

from __future__ import annotations

import json
from datetime import datetime

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.models import Event, Run, User, utcnow
from backend.services.paging import check_page

MAX_KIND_LENGTH = 32
MAX_TEXT_CHARS = 1024
MAX_DATA_BYTES = 8192
_ELLIPSIS = "…"


def _cut(text: str) -> str:
    return text if len(text) <= MAX_TEXT_CHARS else text[:MAX_TEXT_CHARS - 1] + _ELLIPSIS


def _bounded(value):
    """``value`` with every string (keys too) cut to :data:`MAX_TEXT_CHARS`."""
    if isinstance(value, str):
        return _cut(value)
    if isinstance(value, dict):
        return {_cut(str(key)): _bounded(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_bounded(item) for item in value]
    return value


def bounded_data(data: dict | None) -> dict | None:
    """``data`` as stored: strings cut, and at most :data:`MAX_DATA_BYTES` of JSON."""
    if data is None:
        return None
    data = _bounded(data)
    encoded = json.dumps(data, default=str)
    if len(encoded.encode("utf-8")) <= MAX_DATA_BYTES:
        return data
    return {"truncated": True, "preview": encoded[:MAX_DATA_BYTES // 4]}


def add(session: Session, kind: str, message: str, user: User | None = None, run: Run | None = None,
        data: dict | None = None, time: datetime | None = None) -> Event:
    """Add an event to the session without committing (for services that commit it with their change)."""
    if not kind or len(kind) > MAX_KIND_LENGTH:
        raise ValueError(f"event kind must be 1-{MAX_KIND_LENGTH} characters, got {kind!r}")
    event = Event(time=time or utcnow(), kind=kind, message=_cut(message), data=bounded_data(data),
                  user_id=None if user is None else user.id, run_id=None if run is None else run.id)
    session.add(event)
    return event


def record(session: Session, kind: str, message: str, user: User | None = None, run: Run | None = None,
           data: dict | None = None) -> Event:
    """Store one audit event and commit.

    Parameters
    ----------
    kind : str
        What happened (see the module docstring), e.g. ``"limit-trip"``.
    message : str
        One line for a person.
    user, run : optional
        Who did it, and the run it happened in.
    data : dict, optional
        Details as plain JSON.
    """
    event = add(session, kind, message, user=user, run=run, data=data)
    session.commit()
    return event


def list_events(session: Session, *, since: datetime | None = None, kind: str | None = None,
                run_id: int | None = None, offset: int = 0, limit: int = 100) -> list[Event]:
    """Events, newest first, optionally since a time, of one kind, or of one run."""
    check_page(offset, limit)
    query = select(Event).order_by(Event.time.desc(), Event.id.desc())
    if since is not None:
        query = query.where(Event.time >= since)
    if kind is not None:
        query = query.where(Event.kind == kind)
    if run_id is not None:
        query = query.where(Event.run_id == run_id)
    return list(session.scalars(query.offset(offset).limit(limit)))
