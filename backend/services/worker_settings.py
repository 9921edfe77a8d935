"""The worker configuration in use, and changing it (DESIGN §6).

The backend keeps the document the worker runs in ``worker-config.json`` (read
at start, written after every load). Loading a document sends it to the
worker first; only once the worker has accepted it is it the configuration in
use: the file and the audit event follow, best effort (a failure there is
logged, the answer still says what the worker did).

Safety settings. The limits in force (``limits``, or the box preset's
defaults when it is None: so changing the preset may change them too) and
``heartbeat_timeout_s`` (the watchdog that holds the box when the backend
stops sending heartbeats) protect the specimen; a document in which either
differs from the configuration in use is loaded by an admin only, and the
change is audited as ``limits-change`` with the values before and after.
The heartbeat timeout is 0 (the watchdog off: only an admin can load that,
e.g. for a bench test without a backend) or at least
``control_worker.worker.config.MIN_HEARTBEAT_TIMEOUT_S`` (0.5 s, the
document's own validation), whoever loads it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from pydantic import ValidationError
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from backend.core.files import write_atomic
from backend.db.models import User
from backend.services import audit, auth, runs
from control_worker.worker.config import WorkerConfig

log = logging.getLogger(__name__)

MAX_ERRORS_LISTED = 20


class InvalidSettings(ValueError):
    """A document that is not a valid worker configuration.

    ``errors`` lists ``{"loc", "msg", "type"}`` per problem, without the input.
    """

    def __init__(self, message: str, errors: list[dict] | None = None):
        super().__init__(message)
        self.errors = errors or [{"loc": [], "msg": message, "type": "value_error"}]


class SafetyChangeNeedsAdmin(PermissionError):
    """A document changes ``limits`` or ``heartbeat_timeout_s`` and the user is no admin."""


def read_or_create(path: Path) -> WorkerConfig:
    """The configuration in ``path``; the default one, written there, if the file does not exist."""
    if path.exists():
        return WorkerConfig.load(path)
    config = WorkerConfig()
    write_atomic(path, config.model_dump_json(indent=2))
    return config


def validate(document: dict) -> WorkerConfig:
    """``document`` as a :class:`WorkerConfig`; raises :class:`InvalidSettings`."""
    try:
        config = WorkerConfig.model_validate(document)
    except ValidationError as exc:
        errors = [{"loc": list(e["loc"]), "msg": e["msg"], "type": e["type"]}
                  for e in exc.errors(include_url=False, include_context=False, include_input=False)]
        raise InvalidSettings(f"{exc.error_count()} invalid field(s)", errors[:MAX_ERRORS_LISTED]) from None
    return config


def _safety_settings(config: WorkerConfig) -> dict:
    # The geometry too: a wrong calibration moves every pose the controller computes.
    return {"limits": config.limit_settings().model_dump(mode="json"),
            "heartbeat_timeout_s": config.heartbeat_timeout_s,
            "calibration": config.calibration.model_dump(mode="json") if config.calibration else None}


def safety_changes(current: WorkerConfig, new: WorkerConfig) -> dict[str, dict]:
    """The safety settings in force that differ: ``{name: {"from": ..., "to": ...}}`` (JSON values)."""
    before, after = _safety_settings(current), _safety_settings(new)
    return {name: {"from": before[name], "to": after[name]} for name in before if before[name] != after[name]}


def check_change(user: User, current: WorkerConfig, new: WorkerConfig) -> dict[str, dict]:
    """The safety changes of loading ``new``; raises :class:`SafetyChangeNeedsAdmin` if ``user`` may not."""
    changes = safety_changes(current, new)
    if changes and not auth.has_role(user, "admin"):
        raise SafetyChangeNeedsAdmin(f"changing {' and '.join(changes)} needs the admin role")
    return changes


MAX_KEYS_SAID = 8       # changed keys named in a setting-change message (the data has them all)


def changed_keys(old, new, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two JSON documents ("ramp_hold.ramp_time_s")."""
    if isinstance(old, dict) and isinstance(new, dict):
        keys: list[str] = []
        for key in sorted(set(old) | set(new), key=str):
            keys += changed_keys(old.get(key), new.get(key), f"{prefix}{key}.")
        return keys
    return [] if old == new else [prefix.rstrip(".") or "(document)"]


def load_into_worker(session: Session, bridge, user: User, current: WorkerConfig, new: WorkerConfig,
                     source: str, path: Path) -> WorkerConfig:
    """Send ``new`` to the worker; once accepted, write it to ``path`` and audit it.

    Parameters
    ----------
    bridge : WorkerBridge
        Its ``call("load_config", ...)`` raises when the worker refuses or is away;
        then nothing has changed.
    current : WorkerConfig
        The configuration in use, to see which safety settings change.
    source : str
        What was loaded, for the audit (``"settings"``, ``"configuration X v2"``).

    Returns
    -------
    WorkerConfig
        ``new``, now the configuration in use.

    Raises
    ------
    SafetyChangeNeedsAdmin
        Before anything is sent.
    WorkerError, WorkerUnavailable, TimeoutError
        From the bridge: the worker did not take it.
    """
    changes = check_change(user, current, new)
    bridge.call("load_config", {"config": new.model_dump(mode="json")})
    # The worker runs `new` from here on: what follows cannot undo that, so it
    # must not turn the answer into a failure.
    try:
        write_atomic(path, new.model_dump_json(indent=2))
    except OSError:
        log.exception("the configuration loaded from %s could not be written to %s", source, path)
    try:
        run = runs.open_run(session)
        keys = changed_keys(current.model_dump(mode="json"), new.model_dump(mode="json"))
        said = f": {', '.join(keys[:MAX_KEYS_SAID])}{' …' if len(keys) > MAX_KEYS_SAID else ''}" if keys else \
            " (no change)"
        audit.add(session, "setting-change", f"{user.username} loaded {source}{said}", user=user, run=run,
                  data={"source": source, "keys": keys})
        if changes:
            audit.add(session, "limits-change", f"{user.username} changed {', '.join(changes)} ({source})",
                      user=user, run=run, data={"source": source, "changes": changes})
        session.commit()
    except SQLAlchemyError:
        session.rollback()
        log.exception("the audit of loading %s by %s failed", source, user.username)
    return new
