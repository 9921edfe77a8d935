"""The audit log: every state change, who made it, and in which run (DESIGN §9).

Kinds in use: ``login``, ``login-failed``, ``logout``, ``user-create``,
``user-change``, ``control-claim``, ``control-takeover``, ``control-release``,
``configuration-save``, ``run-start``, ``run-stop``, ``run-interrupted``, ``run-reopen``,
``activity-end`` (a function or playlist ended: :mod:`backend.services.activities`), and
for the API layer ``limit-trip``, ``mode-change``, ``setting-change``,
``command``. A kind is at most 32 characters.

Who reads what (:func:`list_events` with ``role``, :func:`as_read_by`): an admin
reads everything. An operator reads every kind but ``login-failed`` (a
username typed at a login can be a password typed in the wrong field). A
viewer, a guest too, reads only the test's own events (:data:`VIEWER_KINDS`
and the kinds starting with :data:`VIEWER_KIND_PREFIXES`: commands, runs,
control, configurations, settings and limits, calibrations, hybrid runs,
remote control), never logins, accounts or invitations. Below admin, no
event shows an address (:data:`ADDRESS_KEYS`: a guest's, a remote client's),
in its data or its message.

What a request can put in an event is bounded, so that no client can grow the
log by more than a few KiB per event: the message and every string inside
``data`` are cut to :data:`MAX_TEXT_CHARS` characters (marked with "…"), and a
``data`` whose JSON is still above :data:`MAX_DATA_BYTES` is replaced by
``{"truncated": true, "preview": <its first characters>}``.
"""

from __future__ import annotations

import json
from datetime import datetime

from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from backend.db.models import Event, Run, User, utcnow
from backend.db.session import station_of
from backend.services.paging import check_page

MAX_KIND_LENGTH = 32
MAX_TEXT_CHARS = 1024
MAX_DATA_BYTES = 8192
_ELLIPSIS = "…"

# What viewers read: the kinds, and the prefixes of kinds, of the test's own events.
VIEWER_KINDS = frozenset({
    "command", "run-start", "run-stop", "run-interrupted", "run-reopen", "activity-end", "configuration-save", "setting-change", "limits-change", "limit-trip", "mode-change",
    "journal-rejected"})
VIEWER_KIND_PREFIXES = ("calibration-", "control-", "hybrid-", "remote-")
# What operators do not read.
ADMIN_ONLY_KINDS = frozenset({"login-failed"})
# The keys of ``data`` that hold an address (a guest's, a remote client's): admins only.
ADDRESS_KEYS = ("address", "client")
HIDDEN_ADDRESS = "[address]"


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
                  user_id=None if user is None else user.id, run_id=None if run is None else run.id,
                  station=station_of(session))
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


def _readable_by(role: str):
    """The SQL condition on :class:`Event` of what ``role`` reads (None: everything)."""
    if role == "admin":
        return None
    if role == "operator":
        return Event.kind.not_in(ADMIN_ONLY_KINDS)
    return or_(Event.kind.in_(VIEWER_KINDS), *(Event.kind.startswith(p) for p in VIEWER_KIND_PREFIXES))


def list_events(session: Session, *, since: datetime | None = None, kind: str | None = None,
                run_id: int | None = None, offset: int = 0, limit: int = 100, role: str = "admin") -> list[Event]:
    """This station's events, newest first, optionally since a time, of one kind, or of one
    run; only the kinds ``role`` reads (see the module docstring), paged after that choice.
    What they show of an address is :func:`as_read_by`'s."""
    check_page(offset, limit)
    query = (select(Event).where(Event.station == station_of(session))
             .order_by(Event.time.desc(), Event.id.desc()))
    readable = _readable_by(role)
    if readable is not None:
        query = query.where(readable)
    if since is not None:
        query = query.where(Event.time >= since)
    if kind is not None:
        query = query.where(Event.kind == kind)
    if run_id is not None:
        query = query.where(Event.run_id == run_id)
    return list(session.scalars(query.offset(offset).limit(limit)))


def as_read_by(event: Event, role: str) -> Event | dict:
    """``event`` as ``role`` reads it: the event itself for an admin, else a copy without the
    addresses of its data (:data:`ADDRESS_KEYS`), each also replaced in its message."""
    if role == "admin":
        return event
    data, message = event.data, event.message
    if isinstance(data, dict) and any(key in data for key in ADDRESS_KEYS):
        for key in ADDRESS_KEYS:
            if isinstance(data.get(key), str) and data[key]:
                message = message.replace(data[key], HIDDEN_ADDRESS)
        data = {key: value for key, value in data.items() if key not in ADDRESS_KEYS}
    return {"id": event.id, "time": event.time, "kind": event.kind, "user_id": event.user_id,
            "run_id": event.run_id, "message": message, "data": data}
