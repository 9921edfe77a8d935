"""Viewer invitations: time-limited links that open viewer sessions without an account.

An admin creates an invitation (a label saying for whom, a lifetime, optionally
one run) and gets a random token, shown once; the database keeps its SHA-256.
Opening the link (:func:`redeem`) starts an *invitation session*: a viewer
session of its own table, with no user behind it, that ends at the earlier of
the invitation's expiry and the usual session lifetime, after the usual idle
timeout (counted from its last request), at once when the invitation is revoked, and — for an invitation
limited to a run — when that run is no longer open (the guest watches that
test, live). Who is behind such a session is a :class:`Guest`: role viewer,
no user id, so it passes every viewer check and no other.

Audited: ``invitation-create``, ``invitation-revoke``, ``invitation-use``
(each session opened, with the address) and ``invitation-refused`` (a link
that is expired, revoked, for a run that ended, or unknown).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, select
from sqlalchemy.orm import Session

from backend.core.security import hash_token, new_session_token
from backend.db.models import Invitation, InvitationSession, Run, User, utcnow
from backend.db.session import station_of
from backend.services import audit, session_use

MAX_LIFETIME = timedelta(days=30)
MIN_LIFETIME = timedelta(minutes=5)
LAST_SEEN_RESOLUTION = timedelta(minutes=1)


class InvitationNotFound(LookupError):
    """No invitation with that id."""


class InvalidInvitation(ValueError):
    """An invitation that cannot be created as asked (lifetime, run)."""


class InvitationUnusable(PermissionError):
    """A link that opens nothing; ``reason`` says why in words for the person holding it."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Guest:
    """Who is behind an invitation session: a viewer with no account (``id`` is None)."""

    invitation_id: int
    label: str
    run_id: int | None
    expires_at: datetime
    id: None = None
    role: str = "viewer"
    disabled: bool = False

    @property
    def username(self) -> str:
        return f"guest: {self.label}"


@dataclass(frozen=True)
class CreatedInvitation:
    """A new invitation and its token (shown once: only its hash is kept)."""

    invitation: Invitation
    token: str


def _state(invitation: Invitation, now: datetime) -> str:
    if invitation.revoked_at is not None:
        return "revoked"
    if invitation.expires_at <= now:
        return "expired"
    return "active"


def describe(invitation: Invitation, now: datetime | None = None) -> dict:
    """The invitation as the admin's list shows it (never its token)."""
    now = now or utcnow()
    return {"id": invitation.id, "label": invitation.label, "role": invitation.role, "run_id": invitation.run_id,
            "created_by": invitation.created_by, "created_at": invitation.created_at,
            "expires_at": invitation.expires_at, "revoked_at": invitation.revoked_at, "uses": invitation.uses,
            "last_used_at": invitation.last_used_at, "state": _state(invitation, now)}


def create(session: Session, admin: User, label: str, lifetime: timedelta, run_id: int | None = None,
           now: datetime | None = None) -> CreatedInvitation:
    """A new viewer invitation valid for ``lifetime`` (5 min to 30 days), optionally for run ``run_id``
    only (which must exist and be open). Raises :class:`InvalidInvitation`; nothing is stored then."""
    now = now or utcnow()
    if not MIN_LIFETIME <= lifetime <= MAX_LIFETIME:
        raise InvalidInvitation(f"an invitation lasts {MIN_LIFETIME} to {MAX_LIFETIME}, not {lifetime}")
    if not label.strip():
        raise InvalidInvitation("say whom the invitation is for (a label)")
    if run_id is not None:
        run = session.get(Run, run_id)
        if run is None or run.station != station_of(session):
            raise InvalidInvitation(f"there is no run {run_id} at this station")
        if run.exit_status is not None:
            raise InvalidInvitation(f"run {run_id} has ended: an invitation for it would open nothing")
    token = new_session_token()
    invitation = Invitation(token_hash=hash_token(token), label=label.strip(), role="viewer", run_id=run_id,
                            created_by=admin.id, created_at=now, expires_at=now + lifetime, uses=0,
                            station=station_of(session))
    session.add(invitation)
    session.flush()
    audit.add(session, "invitation-create", f"{admin.username} invited {invitation.label!r} to watch"
              + (f" run {run_id}" if run_id is not None else ""), user=admin,
              data={"invitation_id": invitation.id, "expires_at": invitation.expires_at.isoformat(),
                    "run_id": run_id}, time=now)
    session.commit()
    return CreatedInvitation(invitation=invitation, token=token)


def list_invitations(session: Session, include_ended: bool = False, now: datetime | None = None) -> list[dict]:
    """This station's invitations, newest first: the active ones, or all with ``include_ended``."""
    now = now or utcnow()
    query = select(Invitation).where(Invitation.station == station_of(session)).order_by(Invitation.id.desc())
    if not include_ended:
        query = query.where(Invitation.revoked_at.is_(None), Invitation.expires_at > now)
    return [describe(invitation, now) for invitation in session.scalars(query)]


def revoke(session: Session, admin: User, invitation_id: int, now: datetime | None = None) -> dict:
    """Revoke an invitation and end every session it opened (audited). Revoking twice changes nothing."""
    now = now or utcnow()
    invitation = session.get(Invitation, invitation_id)
    if invitation is None or invitation.station != station_of(session):
        raise InvitationNotFound(f"there is no invitation {invitation_id}")
    if invitation.revoked_at is None:
        invitation.revoked_at = now
        ended = session.execute(delete(InvitationSession).where(
            InvitationSession.invitation_id == invitation_id)).rowcount
        audit.add(session, "invitation-revoke", f"{admin.username} revoked the invitation of {invitation.label!r}",
                  user=admin, data={"invitation_id": invitation_id, "sessions_ended": ended}, time=now)
        session.commit()
    return describe(invitation, now)


def _unusable_reason(session: Session, invitation: Invitation | None, now: datetime) -> str | None:
    if invitation is None or invitation.station != station_of(session):    # another station's box
        return "This invitation link is not known here. Check that it was copied whole, or ask for a new one."
    if invitation.revoked_at is not None:
        return "This invitation has been withdrawn. Ask the lab for a new one if you should still watch."
    if invitation.expires_at <= now:
        return "This invitation has expired. Ask the lab for a new one."
    if invitation.run_id is not None:
        run = session.get(Run, invitation.run_id)
        if run is None or run.exit_status is not None:
            return "The test this invitation was for has ended. Ask the lab for a new invitation."
    return None


def preview(session: Session, token: str, now: datetime | None = None) -> Invitation:
    """The invitation behind a link, before it is used; raises :class:`InvitationUnusable`."""
    now = now or utcnow()
    invitation = session.scalar(select(Invitation).where(Invitation.token_hash == hash_token(token)))
    reason = _unusable_reason(session, invitation, now)
    if reason is not None:
        raise InvitationUnusable(reason)
    return invitation


def redeem(session: Session, token: str, address: str | None, lifetime: timedelta,
           now: datetime | None = None) -> tuple[str, Guest]:
    """Open a viewer session through the invitation ``token``: ``(session token, guest)``.

    The session lasts ``lifetime`` at most, and never past the invitation's
    expiry. Audited as ``invitation-use``; a link that opens nothing is audited
    as ``invitation-refused`` and raises :class:`InvitationUnusable`.
    """
    now = now or utcnow()
    invitation = session.scalar(select(Invitation).where(Invitation.token_hash == hash_token(token)))
    reason = _unusable_reason(session, invitation, now)
    if reason is not None:
        audit.record(session, "invitation-refused", "an invitation link was refused: " + reason,
                     data={"invitation_id": None if invitation is None else invitation.id, "address": address})
        raise InvitationUnusable(reason)
    session_token = new_session_token()
    expires_at = min(invitation.expires_at, now + lifetime)
    session.add(InvitationSession(token_hash=hash_token(session_token), invitation_id=invitation.id,
                                  created_at=now, expires_at=expires_at, last_seen=now, address=address))
    invitation.uses += 1
    invitation.last_used_at = now
    audit.add(session, "invitation-use", f"{invitation.label!r} opened a viewer session by invitation",
              data={"invitation_id": invitation.id, "address": address, "use": invitation.uses}, time=now)
    session.commit()
    return session_token, _guest(invitation)


def _guest(invitation: Invitation) -> Guest:
    return Guest(invitation_id=invitation.id, label=invitation.label, run_id=invitation.run_id,
                 expires_at=invitation.expires_at)


def resolve(session: Session, token: str, now: datetime | None = None,
            idle_timeout: timedelta | None = None, store: bool = True) -> Guest | None:
    """The guest behind an invitation session token, or None (unknown, ended, idle for
    ``idle_timeout`` since its last request, its invitation revoked or expired, or its run
    no longer open).

    A use, as for a login session (:func:`backend.services.auth.resolve`): noted in
    memory (:mod:`backend.services.session_use`), stored as ``last_seen`` at most once
    a minute, and with ``store=False`` not stored at all here.
    """
    now = now or utcnow()
    key = hash_token(token)
    guest_session = session.scalar(select(InvitationSession).where(InvitationSession.token_hash == key))
    if guest_session is None:
        return None
    invitation = None
    idle = idle_timeout is not None and now - session_use.last_use(key, guest_session.last_seen) >= idle_timeout
    if guest_session.expires_at > now and not idle:
        invitation = session.get(Invitation, guest_session.invitation_id)
    if invitation is None or _unusable_reason(session, invitation, now) is not None:
        session_use.forget(key)
        return None
    if store and now - guest_session.last_seen >= LAST_SEEN_RESOLUTION:
        guest_session.last_seen = now
        session.commit()
    session_use.record(key, guest_session.last_seen, now)
    return _guest(invitation)


def end_session(session: Session, token: str) -> bool:
    """End an invitation session (its guest logged out; audited); False when there was none."""
    guest_session = session.scalar(select(InvitationSession).where(
        InvitationSession.token_hash == hash_token(token)))
    if guest_session is None:
        return False
    invitation = session.get(Invitation, guest_session.invitation_id)
    session.delete(guest_session)
    audit.add(session, "logout", f"guest {invitation.label!r} left", data={"invitation_id": invitation.id})
    session.commit()
    session_use.forget(guest_session.token_hash)
    return True


def purge_ended(session: Session, now: datetime | None = None, idle_timeout: timedelta | None = None) -> int:
    """Delete invitation sessions that expired or went unused for ``idle_timeout``; returns how many."""
    now = now or utcnow()
    ended = InvitationSession.expires_at <= now
    if idle_timeout is not None:
        ended = ended | (InvitationSession.last_seen <= now - idle_timeout)
    result = session.execute(delete(InvitationSession).where(ended))
    session.commit()
    return result.rowcount
