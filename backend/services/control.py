"""Exclusive control of the box: one operator at a time (DESIGN §9).

The lease is a single row (``control_lease``). An operator claims it when
nobody holds it, when they hold it already, or when the holder can no longer
use it (every session of theirs expired, or the account disabled: a closed
browser must not lock the box). An admin may take it over from anyone
(``force=True``). Every change of holder is audited.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.models import ControlLease, User, utcnow
from backend.services import audit
from backend.services.auth import has_active_session, require_role

_LEASE_ID = 1


class ControlHeld(RuntimeError):
    """Somebody else holds control."""

    def __init__(self, holder: User):
        super().__init__(f"{holder.username} holds control")
        self.holder = holder


class NotInControl(PermissionError):
    """The user does not hold control."""


def holder(session: Session) -> User | None:
    """Who holds control now, or None."""
    lease = session.get(ControlLease, _LEASE_ID)
    return None if lease is None else session.get(User, lease.holder_id)


def claim(session: Session, user: User, force: bool = False, now: datetime | None = None) -> ControlLease:
    """Take control for ``user`` (an operator or admin).

    Parameters
    ----------
    force : bool
        Take over from a holder whose sessions are still valid; admins only.

    Raises
    ------
    InsufficientRole
        ``user`` is a viewer, or not an admin while forcing a takeover.
    ControlHeld
        Another user holds control and can still use it.
    """
    require_role(user, "operator")
    now = now or utcnow()
    lease = session.get(ControlLease, _LEASE_ID)
    if lease is not None and lease.holder_id == user.id:
        return lease
    if lease is None:
        lease = ControlLease(id=_LEASE_ID, holder_id=user.id, since=now)
        session.add(lease)
        audit.add(session, "control-claim", f"{user.username} took control", user=user, time=now)
    else:
        previous = session.get(User, lease.holder_id)
        if not previous.disabled and has_active_session(session, previous, now):
            if not force:
                raise ControlHeld(previous)
            require_role(user, "admin")
            kind, message = "control-takeover", f"{user.username} took control over from {previous.username}"
        else:
            kind = "control-claim"
            message = f"{user.username} took control ({previous.username}'s sessions ended)"
        lease.holder_id, lease.since = user.id, now
        audit.add(session, kind, message, user=user, time=now, data={"previous": previous.username})
    try:
        session.commit()
    except IntegrityError:  # another claim inserted the lease since the read above
        session.rollback()
        raise ControlHeld(holder(session)) from None
    return lease


def release(session: Session, user: User) -> bool:
    """Give control up; False when ``user`` did not hold it (nothing changes)."""
    lease = session.get(ControlLease, _LEASE_ID)
    if lease is None or lease.holder_id != user.id:
        return False
    session.delete(lease)
    audit.add(session, "control-release", f"{user.username} released control", user=user)
    session.commit()
    return True


def require_control(session: Session, user: User) -> None:
    """Raise :class:`NotInControl` unless ``user`` holds control (for motion commands)."""
    lease = session.get(ControlLease, _LEASE_ID)
    if lease is None or lease.holder_id != user.id:
        raise NotInControl(f"{user.username} does not hold control")
