"""User accounts: creation with validation, role and password changes, the first admin.

Roles (DESIGN §9): ``viewer`` monitors and reads the archives; ``operator``
also controls the box, runs tests and saves configurations; ``admin`` also
manages users, limits, calibration acceptance and gateway keys. Users are
disabled rather than deleted, so the audit log keeps naming them. The last
enabled admin can be neither demoted nor disabled.
"""

from __future__ import annotations

import re
import secrets

from sqlalchemy import delete, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.core.security import hash_password
from backend.db.models import ROLES, ControlLease, Event, LoginSession, User
from backend.services import audit

USERNAME_PATTERN = re.compile(r"[a-z0-9_.-]{3,32}")
MIN_PASSWORD_LENGTH = 10
# Far above any passphrase; bounds the work a login request can ask of scrypt.
MAX_PASSWORD_LENGTH = 1024
FIRST_ADMIN = "admin"
# 15 random bytes: a 20-character URL-safe password, 120 bits.
GENERATED_PASSWORD_BYTES = 15


class InvalidUser(ValueError):
    """A username, password or role that does not pass validation."""


class UsernameTaken(InvalidUser):
    """Another user has this name."""


class UserNotFound(LookupError):
    """No user of that name."""


class LastAdmin(RuntimeError):
    """The change would leave no enabled admin."""


def validate_username(username: str) -> None:
    """3-32 characters from ``a-z 0-9 _ . -``; raises :class:`InvalidUser`."""
    if not USERNAME_PATTERN.fullmatch(username):
        raise InvalidUser(f"username {username!r}: use 3-32 characters from a-z, 0-9, '_', '.', '-'")


def validate_password(password: str) -> None:
    """At least 10 characters (at most 1024); raises :class:`InvalidUser`."""
    if not MIN_PASSWORD_LENGTH <= len(password) <= MAX_PASSWORD_LENGTH:
        raise InvalidUser(f"a password needs {MIN_PASSWORD_LENGTH}-{MAX_PASSWORD_LENGTH} characters")


def validate_role(role: str) -> None:
    """One of ``viewer``, ``operator``, ``admin``; raises :class:`InvalidUser`."""
    if role not in ROLES:
        raise InvalidUser(f"role {role!r}: use one of {', '.join(ROLES)}")


def get_by_username(session: Session, username: str) -> User | None:
    return session.scalar(select(User).where(User.username == username))


def get(session: Session, username: str) -> User:
    """The user named ``username``; raises :class:`UserNotFound`."""
    user = get_by_username(session, username)
    if user is None:
        raise UserNotFound(f"no user {username!r:.64}")
    return user


def list_users(session: Session) -> list[User]:
    return list(session.scalars(select(User).order_by(User.username)))


def list_accounts(session: Session) -> list[tuple[User, object, int]]:
    """Every user with their last login (the newest ``login`` event, None if never or
    purged from the log) and how many sessions they have open, by username."""
    last_login = dict(session.execute(select(Event.user_id, func.max(Event.time))
                                      .where(Event.kind == "login").group_by(Event.user_id)).all())
    open_sessions = dict(session.execute(select(LoginSession.user_id, func.count())
                                         .group_by(LoginSession.user_id)).all())
    return [(user, last_login.get(user.id), open_sessions.get(user.id, 0)) for user in list_users(session)]


def create_user(session: Session, username: str, password: str, role: str = "viewer",
                created_by: User | None = None) -> User:
    """Validate and store a new user (audited as ``user-create``).

    Raises
    ------
    InvalidUser
        Bad username, password or role.
    UsernameTaken
        The name exists already.
    """
    validate_username(username)
    validate_password(password)
    validate_role(role)
    if get_by_username(session, username) is not None:
        raise UsernameTaken(f"username {username!r} is taken")
    user = User(username=username, password_hash=hash_password(password), role=role, disabled=False)
    session.add(user)
    try:
        session.flush()
    except IntegrityError as exc:  # created concurrently since the check above
        session.rollback()
        raise UsernameTaken(f"username {username!r} is taken") from exc
    audit.add(session, "user-create", f"user {username} created with role {role}", user=created_by,
              data={"username": username, "role": role})
    session.commit()
    return user


def _revoke_sessions(session: Session, user: User) -> None:
    session.execute(delete(LoginSession).where(LoginSession.user_id == user.id))


def _drop_control(session: Session, user: User, why: str, changed_by: User | None) -> None:
    """End ``user``'s control lease, if they hold it (not committed): a user who may
    no longer move the box must not keep it locked for everybody else."""
    lease = session.scalar(select(ControlLease).where(ControlLease.holder_id == user.id))
    if lease is not None:
        session.delete(lease)
        audit.add(session, "control-release", f"{user.username} lost control: {why}", user=changed_by,
                  data={"username": user.username, "reason": why})


def _check_admin_remains(session: Session, user: User) -> None:
    others = session.scalar(select(func.count()).select_from(User).where(
        User.role == "admin", User.disabled.is_(False), User.id != user.id))
    if user.role == "admin" and not user.disabled and others == 0:
        raise LastAdmin(f"{user.username} is the last enabled admin")


def update_user(session: Session, user: User, *, password: str | None = None, role: str | None = None,
                disabled: bool | None = None, changed_by: User | None = None) -> None:
    """Change a user's password, role and/or enabled state: all or nothing, one commit.

    Everything is validated before anything changes. A new password or
    disabling ends all the user's sessions; a role of ``viewer`` or disabling
    ends their control lease. Each change is audited as ``user-change``.

    Parameters
    ----------
    password, role, disabled : optional
        What to change; None leaves it as it is.
    changed_by : User, optional
        Who changes it, for the audit.

    Raises
    ------
    InvalidUser
        A bad password or role.
    LastAdmin
        The change would leave no enabled admin.
    """
    if password is not None:
        validate_password(password)
    if role is not None:
        validate_role(role)
    demoted = role is not None and role != "admin"
    if demoted or disabled:
        _check_admin_remains(session, user)
    name = user.username
    if password is not None:
        user.password_hash = hash_password(password)
        audit.add(session, "user-change", f"password of {name} changed", user=changed_by,
                  data={"username": name, "change": "password"})
    if role is not None:
        previous, user.role = user.role, role
        audit.add(session, "user-change", f"role of {name}: {previous} -> {role}", user=changed_by,
                  data={"username": name, "change": "role", "from": previous, "to": role})
        if role == "viewer":
            _drop_control(session, user, f"role changed to {role}", changed_by)
    if disabled is not None:
        user.disabled = disabled
        state = "disabled" if disabled else "enabled"
        audit.add(session, "user-change", f"user {name} {state}", user=changed_by,
                  data={"username": name, "change": state})
        if disabled:
            _drop_control(session, user, "account disabled", changed_by)
    if password is not None or disabled:
        _revoke_sessions(session, user)
    session.commit()


def ensure_first_admin(session: Session, password_from_env: str | None) -> str | None:
    """On first start (no users at all), create the user ``admin``.

    Parameters
    ----------
    password_from_env : str or None
        The password to give it (``LBCB_OM_ADMIN_PASSWORD``); None for a random one.

    Returns
    -------
    str or None
        The generated password, to print once; None when the password came from
        the environment or users exist already.
    """
    if session.scalar(select(func.count()).select_from(User)):
        return None
    generated = password_from_env is None
    password = secrets.token_urlsafe(GENERATED_PASSWORD_BYTES) if generated else password_from_env
    create_user(session, FIRST_ADMIN, password, role="admin")
    return password if generated else None
