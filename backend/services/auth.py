"""Logins, session tokens and role checks.

A login issues a random bearer token (:func:`backend.core.security.new_session_token`);
the database keeps only its SHA-256. A session lasts a fixed time from the
login (``session_hours`` in the settings, 12 h by default), however active it
is, and ends sooner when it goes unused for the idle timeout the caller gives
(the API passes ``session_idle_minutes``, 30 min by default), counted from its
last request: :func:`resolve` notes every use in memory
(:mod:`backend.services.session_use`) and stores ``last_seen`` at most once a
minute, and the idle check takes the later of the two. A disabled user's tokens
resolve to nobody. Ended sessions are deleted by :func:`purge_expired` (a
periodic task of the backend), which stores the uses only memory knows first.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from functools import cache

from sqlalchemy import delete, select, update
from sqlalchemy.orm import Session

from backend.core.security import hash_password, hash_token, new_session_token, verify_password
from backend.db.models import ROLES, InvitationSession, LoginSession, User, utcnow
from backend.services import audit, invitations, session_use
from backend.services.users import get_by_username

DEFAULT_SESSION_LIFETIME = timedelta(hours=12)
# last_seen is stored at most this often, so that requests do not each write
# (the uses in between are kept in memory: backend.services.session_use).
LAST_SEEN_RESOLUTION = timedelta(minutes=1)


class AuthenticationFailed(PermissionError):
    """Unknown user, wrong password or disabled account (deliberately not told apart)."""


class InsufficientRole(PermissionError):
    """The user's role does not allow the action."""


@cache
def _dummy_hash() -> str:
    """Checked when the username is unknown, so that the answer takes as long as
    for a wrong password and does not tell which usernames exist."""
    return hash_password("not the password of anybody")


@cache
def password_check_s() -> float:
    """How long one password check takes here (measured once): what an answer that skips the
    check waits instead, so that its timing does not tell an unknown name from a known one."""
    encoded = _dummy_hash()
    start = time.perf_counter()
    verify_password("not the password of anybody either", encoded)
    return time.perf_counter() - start


def is_user(session: Session, username: str) -> bool:
    """Whether ``username`` names a user (a disabled one too); the login throttle keeps
    the records of real users apart from those of unknown names."""
    return get_by_username(session, username) is not None


@dataclass(frozen=True)
class IssuedSession:
    """A successful login: the token to hand to the client (shown once) and its expiry."""

    token: str
    user: User
    expires_at: datetime


def login(session: Session, username: str, password: str,
          lifetime: timedelta = DEFAULT_SESSION_LIFETIME, now: datetime | None = None) -> IssuedSession:
    """Check the password and open a session (audited as ``login`` / ``login-failed``).

    Raises
    ------
    AuthenticationFailed
    """
    now = now or utcnow()
    user = get_by_username(session, username)
    if user is None:
        verify_password(password, _dummy_hash())
    if user is None or not verify_password(password, user.password_hash) or user.disabled:
        audit.record(session, "login-failed", f"failed login as {username!r}", user=user,
                     data={"username": username})
        raise AuthenticationFailed("wrong username or password")
    token = new_session_token()
    expires_at = now + lifetime
    session.add(LoginSession(token_hash=hash_token(token), user_id=user.id, created_at=now,
                             expires_at=expires_at, last_seen=now))
    audit.add(session, "login", f"{user.username} logged in", user=user, time=now)
    session.commit()
    return IssuedSession(token=token, user=user, expires_at=expires_at)


def _ended(login_session: LoginSession, last_use: datetime, now: datetime, idle_timeout: timedelta | None) -> bool:
    """Expired, or unused for ``idle_timeout`` since ``last_use`` (its latest request)."""
    idle = idle_timeout is not None and now - last_use >= idle_timeout
    return login_session.expires_at <= now or idle


def resolve(session: Session, token: str, now: datetime | None = None,
            idle_timeout: timedelta | None = None, store: bool = True) -> User | invitations.Guest | None:
    """The user a token belongs to, or None (unknown, expired, unused for ``idle_timeout``
    since its last request when one is given, or the user disabled); for a session opened
    by an invitation, its :class:`~backend.services.invitations.Guest`.

    A session resolved is a use: noted in memory, and stored as ``last_seen`` when
    the stored one is a minute old or more. ``store=False`` only reads the database
    (for the paths that must not wait on a writer); the use is stored later, by
    another request or by :func:`purge_expired`.
    """
    now = now or utcnow()
    key = hash_token(token)
    login_session = session.scalar(select(LoginSession).where(LoginSession.token_hash == key))
    if login_session is None:
        return invitations.resolve(session, token, now, idle_timeout, store=store)
    user = None
    if not _ended(login_session, session_use.last_use(key, login_session.last_seen), now, idle_timeout):
        user = session.get(User, login_session.user_id)
    if user is None or user.disabled:
        session_use.forget(key)
        return None
    if store and now - login_session.last_seen >= LAST_SEEN_RESOLUTION:
        login_session.last_seen = now
        session.commit()
    session_use.record(key, login_session.last_seen, now)
    return user


def logout(session: Session, token: str) -> bool:
    """End the session of a token (audited); False when there was none."""
    login_session = session.scalar(select(LoginSession).where(LoginSession.token_hash == hash_token(token)))
    if login_session is None:
        return invitations.end_session(session, token)
    user = session.get(User, login_session.user_id)
    session.delete(login_session)
    audit.add(session, "logout", f"{user.username} logged out", user=user)
    session.commit()
    session_use.forget(login_session.token_hash)
    return True


def has_active_session(session: Session, user: User, now: datetime | None = None) -> bool:
    """Whether any of the user's sessions is still valid."""
    now = now or utcnow()
    return session.scalar(select(LoginSession.id).where(
        LoginSession.user_id == user.id, LoginSession.expires_at > now).limit(1)) is not None


def store_uses(session: Session) -> None:
    """Write the uses only memory knows (:mod:`backend.services.session_use`) as the
    sessions' ``last_seen``, login and invitation sessions alike."""
    uses = session_use.unstored()
    for key, was, latest in uses:
        for table in (LoginSession, InvitationSession):
            older = table.last_seen < latest if was is None else table.last_seen == was
            session.execute(update(table).where(table.token_hash == key, older).values(last_seen=latest))
    session.commit()
    for key, was, latest in uses:
        session_use.stored(key, was, latest)


def purge_expired(session: Session, now: datetime | None = None, idle_timeout: timedelta | None = None) -> int:
    """Delete sessions, invitation sessions too, that expired (or went unused for ``idle_timeout``
    since their last request: the uses only memory knows are stored first); returns how many."""
    now = now or utcnow()
    store_uses(session)
    ended = LoginSession.expires_at <= now
    if idle_timeout is not None:
        ended = ended | (LoginSession.last_seen <= now - idle_timeout)
    result = session.execute(delete(LoginSession).where(ended))
    session.commit()
    return result.rowcount + invitations.purge_ended(session, now, idle_timeout)


def has_role(user: User, role: str) -> bool:
    """Whether ``user``'s role is ``role`` or above (viewer < operator < admin)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}")
    return not user.disabled and ROLES.index(user.role) >= ROLES.index(role)


def require_role(user: User, role: str) -> None:
    """Raise :class:`InsufficientRole` unless ``user`` has ``role`` or above."""
    if not has_role(user, role):
        raise InsufficientRole(f"{user.username} ({user.role}) may not do this: {role} needed")
