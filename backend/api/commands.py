"""Worker commands as the API offers them: who may send each, and the audit.

:func:`execute` sends a command from a request's thread, with the session
resolved from the database. ``estop`` and ``fault_reset`` take their own path
instead (:mod:`backend.api.estop`), whose answer never waits on the database;
the roles and the control check are this table's all the same.
"""

from __future__ import annotations

import logging

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from backend.db.models import User
from backend.services import audit, auth, control, runs

log = logging.getLogger(__name__)

# method -> (role needed, whether the sender must hold control)
COMMANDS: dict[str, tuple[str, bool]] = {
    "status": ("viewer", False),
    "estop": ("operator", False),            # any operator, at any time (DESIGN §9)
    "auto_balance": ("operator", True),
    "pressure": ("operator", True),
    "fault_reset": ("operator", True),
    "jog": ("operator", True),
    "move": ("operator", True),
    "step": ("operator", True),
    "function": ("operator", True),
    "playlist": ("operator", True),
    "cancel": ("operator", True),
    "reset_timing": ("operator", False),      # diagnostics: restarts the loop's timing statistics
    "attach_specimen": ("operator", True),    # simulation: the specimen's zero is the pose now
    "calibrate": ("operator", True),          # drives the paths; accepting: /api/calibration (admin)
    "calibration_import": ("operator", True),  # a real instrument's readings of the stops, CSV
    "calibration_reject": ("operator", True),  # as POST /api/calibration/reject; accepting: REST, admin
    "measure_stiffness": ("operator", True),   # probes the specimen: mixed mode's first K
    "stiffness_status": ("viewer", False),     # where that K comes from, and the last measurement
}
# The gateway's role: the only worker commands a remote coordinator's
# accepted requests become; no pressure, reset, calibration or configuration.
GATEWAY_COMMANDS: frozenset[str] = frozenset({"status", "step", "cancel"})
# Commands whose result is part of their audit event (stored with the open run).
RESULT_AUDITED = frozenset({"attach_specimen"})


class CommandRefused(Exception):
    """A command the backend does not send (its status and JSON-RPC code: :mod:`backend.api.errors`)."""


class UnknownCommand(CommandRefused, LookupError):
    """No such command."""


class CommandForbidden(CommandRefused, PermissionError):
    """The user's role does not allow the command."""


class CommandNeedsControl(CommandRefused, PermissionError):
    """A motion command from a user who does not hold control."""


def authorize(session: Session, user: User, method: str) -> None:
    """Raise a :class:`CommandRefused` unless ``user`` may send ``method`` now."""
    if method not in COMMANDS:
        raise UnknownCommand(f"unknown command {method!r:.64}; known: {', '.join(sorted(COMMANDS))}")
    role, needs_control = COMMANDS[method]
    if not auth.has_role(user, role):
        raise CommandForbidden(f"{method} needs the {role} role")
    if needs_control:
        try:
            control.require_control(session, user)
        except control.NotInControl as exc:
            raise CommandNeedsControl(f"{exc}: claim control first") from None


def authorize_gateway(method: str) -> None:
    """Raise :class:`CommandForbidden` unless the gateway's role may send ``method``."""
    if method not in GATEWAY_COMMANDS:
        raise CommandForbidden(f"the gateway may not send {method!r:.64}")


def execute(session: Session, bridge, user: User, method: str, params: dict):
    """Check, send to the worker, audit (state changes only); the worker's result.

    Once the command is sent its answer is the worker's: the audit comes after,
    best effort (a failed audit write is logged, the result returned all the same).

    Raises
    ------
    CommandRefused
        Before anything is sent.
    WorkerError, WorkerUnavailable, TimeoutError
        From the bridge.
    """
    authorize(session, user, method)
    result = bridge.call(method, params)
    if method != "status":
        audit_sent(session, user, method, params, result if method in RESULT_AUDITED else None)
    return result


def audit_sent(session: Session, user: User, method: str, params: dict, result=None) -> None:
    """Record a sent command as a ``command`` event in the open run (with the worker's
    ``result`` when given); log, never raise, on failure."""
    data = {"method": method, "params": params}
    if result is not None:
        data["result"] = result
    try:
        audit.record(session, "command", f"{user.username}: {method}", user=user, run=runs.open_run(session),
                     data=data)
    except SQLAlchemyError:
        session.rollback()
        log.exception("the audit of %s by %s failed (the command was sent)", method, user.username)
