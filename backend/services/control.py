"""Exclusive control of the box: one operator at a time (DESIGN §9).

The lease is one row per station (``control_lease``). An operator claims it when
nobody holds it, when they hold it already, or when the holder can no longer
use it (every session of theirs expired, or the account disabled: a closed
browser must not lock the box). An admin may take it over from anyone
(``force=True``), giving a reason. The holder may hand it to whoever asked
for it (:mod:`backend.services.control_handover` keeps the requests), and a
holder whose sessions ended loses it. Every change of holder is audited, with
who and why.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.models import ControlLease, User, utcnow
from backend.db.session import station_of
from backend.services import audit
from backend.services.auth import has_active_session, require_role

MAX_REASON_LENGTH = 200         # characters of a takeover's reason


class ControlHeld(RuntimeError):
    """Somebody else holds control."""

    def __init__(self, holder: User):
        super().__init__(f"{holder.username} holds control")
        self.holder = holder


class NotInControl(PermissionError):
    """The user does not hold control."""


def holder(session: Session) -> User | None:
    """Who holds control of this station now, or None."""
    current = lease(session)
    return None if current is None else session.get(User, current.holder_id)


def lease(session: Session) -> ControlLease | None:
    """This station's lease row (holder and since when), or None."""
    return session.scalar(select(ControlLease).where(ControlLease.station == station_of(session)))


def displaces(session: Session, user: User, force: bool = False, now: datetime | None = None) -> User | None:
    """Whom a :func:`claim` by ``user`` would take control from (None: nobody, or ``user``
    holds it already), raising as :func:`claim` would; changes nothing."""
    require_role(user, "operator")
    current = holder(session)
    if current is None or current.id == user.id:
        return None
    if not current.disabled and has_active_session(session, current, now or utcnow()):
        if not force:
            raise ControlHeld(current)
        require_role(user, "admin")
    return current


def claim(session: Session, user: User, force: bool = False, now: datetime | None = None,
          reason: str | None = None, held: dict | None = None) -> ControlLease:
    """Take control for ``user`` (an operator or admin).

    Parameters
    ----------
    force : bool
        Take over from a holder whose sessions are still valid; admins only, with a ``reason``.
    reason : str, optional
        Why an admin takes over (stored with the audit event; required for a takeover).
    held : dict, optional
        What holding the box did before the change (``backend.services.control_handover``),
        stored with the audit event.

    Raises
    ------
    InsufficientRole
        ``user`` is a viewer, or not an admin while forcing a takeover.
    ControlHeld
        Another user holds control and can still use it.
    ValueError
        A takeover without a reason.
    """
    now = now or utcnow()
    previous = displaces(session, user, force, now)
    current = lease(session)
    if current is not None and current.holder_id == user.id:
        return current
    extra = {} if held is None else {"held": held}
    if current is None:
        current = ControlLease(holder_id=user.id, since=now, station=station_of(session))
        session.add(current)
        audit.add(session, "control-claim", f"{user.username} took control", user=user, time=now,
                  data=extra or None)
    else:
        if not previous.disabled and has_active_session(session, previous, now):
            reason = (reason or "").strip()
            if not reason:
                raise ValueError("taking control over needs a reason")
            kind = "control-takeover"
            message = f"{user.username} took control over from {previous.username}: {reason}"
            extra["reason"] = reason
        else:
            kind = "control-claim"
            message = f"{user.username} took control ({previous.username}'s sessions ended)"
        current.holder_id, current.since = user.id, now
        audit.add(session, kind, message, user=user, time=now, data={"previous": previous.username, **extra})
    try:
        session.commit()
    except IntegrityError:  # another claim inserted the lease since the read above
        session.rollback()
        raise ControlHeld(holder(session)) from None
    return current


def hand_over(session: Session, giver: User, taker: User, held: dict | None = None) -> ControlLease:
    """``giver`` (the holder) hands control to ``taker`` (who asked for it); audited as
    ``control-handover``.

    Raises
    ------
    NotInControl
        ``giver`` does not hold control.
    InsufficientRole
        ``taker`` may not hold control (a viewer, or disabled).
    """
    require_role(taker, "operator")
    current = lease(session)
    if current is None or current.holder_id != giver.id:
        raise NotInControl(f"{giver.username} does not hold control")
    now = utcnow()
    current.holder_id, current.since = taker.id, now
    audit.add(session, "control-handover", f"{giver.username} handed control to {taker.username}",
              user=giver, time=now, data={"previous": giver.username, "holder": taker.username,
                                          **({} if held is None else {"held": held})})
    session.commit()
    return current


def release(session: Session, user: User) -> bool:
    """Give control up; False when ``user`` did not hold it (nothing changes)."""
    current = lease(session)
    if current is None or current.holder_id != user.id:
        return False
    session.delete(current)
    audit.add(session, "control-release", f"{user.username} released control", user=user)
    session.commit()
    return True


def release_ended(session: Session, user: User, cause: str, held: dict | None = None) -> bool:
    """Control taken from ``user`` because their session ended (``cause``: logged out, expired,
    idle, pages closed); audited as ``control-session-ended``. False when ``user`` did not hold it."""
    current = lease(session)
    if current is None or current.holder_id != user.id:
        return False
    session.delete(current)
    audit.add(session, "control-session-ended",
              f"{user.username}'s session ended ({cause}): control released, the box holds", user=user,
              data={"previous": user.username, "cause": cause, **({} if held is None else {"held": held})})
    session.commit()
    return True


def require_control(session: Session, user: User) -> None:
    """Raise :class:`NotInControl` unless ``user`` holds control (for motion commands)."""
    current = lease(session)
    if current is None or current.holder_id != user.id:
        raise NotInControl(f"{user.username} does not hold control")
