"""Named, versioned configuration documents (DESIGN §6).

A configuration is a JSON object (box preset, hand, control point, gains,
tolerances, limits, specimen, gateway mappings) validated by the caller before
it is saved. Saving under an existing name stores the next version (1, 2, ...);
versions are never changed or deleted, so a run's configuration can always be
traced. The exchange format (:func:`export_document` / :func:`import_document`)
is a JSON object ``{"name", "version", "comment", "created_at", "document"}``.
"""

from __future__ import annotations

import json

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from backend.db.models import Configuration, User
from backend.services import audit

MAX_NAME_LENGTH = 100


class ConfigurationNotFound(LookupError):
    """No configuration (or no such version) of that name."""


class InvalidConfiguration(ValueError):
    """A bad name, document or exchange file."""


class ConcurrentSave(RuntimeError):
    """Another save took the same version number; saving again gives the next one."""


def check_name(name: str) -> None:
    """Raise :class:`InvalidConfiguration` unless ``name`` is 1-:data:`MAX_NAME_LENGTH`
    printable characters (no control characters) without leading or trailing spaces, and
    one that its address ``/api/configurations/{name}`` reaches: no ``/`` (the router
    takes it, encoded or not, as a separator) and not ``.`` or ``..`` (dot segments)."""
    if not isinstance(name, str) or not name or len(name) > MAX_NAME_LENGTH or name != name.strip() \
            or not name.isprintable() or "/" in name or name in (".", ".."):
        raise InvalidConfiguration(f"configuration name {name!r}: 1-{MAX_NAME_LENGTH} printable "
                                   "characters, no leading or trailing spaces, no '/', not '.' or '..'")


def _check(name: str, document) -> None:
    check_name(name)
    if not isinstance(document, dict):
        raise InvalidConfiguration("a configuration document is a JSON object")


def save(session: Session, name: str, document: dict, user: User | None = None,
         comment: str = "") -> Configuration:
    """Store ``document`` as the next version of ``name`` (audited as ``configuration-save``).

    Raises
    ------
    InvalidConfiguration
    ConcurrentSave
    """
    _check(name, document)
    latest = session.scalar(select(func.max(Configuration.version)).where(Configuration.name == name))
    configuration = Configuration(name=name, version=(latest or 0) + 1, document=document, comment=comment,
                                  created_by=None if user is None else user.id)
    session.add(configuration)
    try:
        session.flush()
    except IntegrityError as exc:
        session.rollback()
        raise ConcurrentSave(f"{name} version {(latest or 0) + 1} was saved meanwhile") from exc
    audit.add(session, "configuration-save", f"configuration {name} version {configuration.version} saved",
              user=user, data={"name": name, "version": configuration.version})
    session.commit()
    return configuration


def list_latest(session: Session) -> list[Configuration]:
    """The latest version of every configuration, by name."""
    latest = (select(Configuration.name, func.max(Configuration.version).label("version"))
              .group_by(Configuration.name).subquery())
    same = (Configuration.name == latest.c.name) & (Configuration.version == latest.c.version)
    query = select(Configuration).join(latest, same).order_by(Configuration.name)
    return list(session.scalars(query))


def get(session: Session, name: str, version: int | None = None) -> Configuration:
    """One version of ``name``, the latest by default; raises :class:`ConfigurationNotFound`."""
    query = select(Configuration).where(Configuration.name == name)
    if version is None:
        query = query.order_by(Configuration.version.desc()).limit(1)
    else:
        query = query.where(Configuration.version == version)
    configuration = session.scalar(query)
    if configuration is None:
        suffix = "" if version is None else f" version {version}"
        raise ConfigurationNotFound(f"no configuration {name!r}{suffix}")
    return configuration


def versions(session: Session, name: str) -> list[Configuration]:
    """Every version of ``name``, oldest first (empty for an unknown name)."""
    return list(session.scalars(select(Configuration).where(Configuration.name == name)
                                .order_by(Configuration.version)))


def export_document(configuration: Configuration) -> dict:
    """The exchange object of one configuration version (JSON-serialisable)."""
    return {"name": configuration.name, "version": configuration.version, "comment": configuration.comment,
            "created_at": configuration.created_at.isoformat(), "document": configuration.document}


def import_document(session: Session, exported: dict | str, user: User | None = None) -> Configuration:
    """Save an exchange object (or its JSON text) as the next version of its name.

    The exported ``version`` and ``created_at`` are not kept: the import is a
    new version here, like any save. The name is checked as for a save
    (:func:`check_name`) before anything else; the document is stored as given,
    so the caller passes it validated and normalised, as for :func:`save`.
    Raises :class:`InvalidConfiguration`.
    """
    if isinstance(exported, str):
        try:
            exported = json.loads(exported)
        except json.JSONDecodeError as exc:
            raise InvalidConfiguration(f"not JSON: {exc}") from exc
    if (not isinstance(exported, dict) or not isinstance(exported.get("name"), str)
            or "document" not in exported):
        raise InvalidConfiguration('an exported configuration has "name" and "document"')
    check_name(exported["name"])
    comment = exported.get("comment", "")
    if not isinstance(comment, str):
        raise InvalidConfiguration('"comment" is a string')
    return save(session, exported["name"], exported["document"], user=user, comment=comment)


def diff_documents(a, b, path: str = "") -> list[dict]:
    """Every difference between two documents: ``{"path", "a", "b"}``, paths like
    ``ramp_hold.tolerance_m[2]``, in document order; a side that lacks the key has
    ``None`` there and ``"missing"`` naming it. Lists of equal length are compared
    item by item, others as a whole."""
    if isinstance(a, dict) and isinstance(b, dict):
        found: list[dict] = []
        for key in [*a, *(k for k in b if k not in a)]:
            where = f"{path}.{key}" if path else str(key)
            if key not in a or key not in b:
                found.append({"path": where, "a": a.get(key), "b": b.get(key),
                              "missing": "a" if key not in a else "b"})
            else:
                found += diff_documents(a[key], b[key], where)
        return found
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for k, (x, y) in enumerate(zip(a, b)) for d in diff_documents(x, y, f"{path}[{k}]")]
    return [] if a == b and type(a) is type(b) else [{"path": path, "a": a, "b": b}]
