"""Worker commands as the API offers them: who may send each, and the audit.

:func:`execute` sends a command from a request's thread, with the session
resolved from the database. ``estop`` and ``fault_reset`` take their own path
instead (:mod:`backend.api.estop`), whose answer never waits on the database;
the roles and the control check are this table's all the same.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from backend.api.command_messages import describe
from backend.db.models import User
from backend.runtime.bridge import WorkerUnavailable
from backend.services import audit, auth, control, runs
from control_worker.worker.client import WorkerError

log = logging.getLogger(__name__)


class Command(NamedTuple):
    """Who may send a command, and what the archive keeps of it."""

    role: str                   # the role needed
    needs_control: bool         # whether the sender must hold control
    read_only: bool = False     # a query: changes nothing, so it is not audited
    activity: bool = False      # starts a function or playlist, recorded in the run (services.activities)


COMMANDS: dict[str, Command] = {
    "status": Command("viewer", False, read_only=True),
    "estop": Command("operator", False),            # any operator, at any time (DESIGN §9)
    "auto_balance": Command("operator", True),
    "pressure": Command("operator", True),
    "fault_reset": Command("operator", True),
    "jog": Command("operator", True),
    "move": Command("operator", True),
    "step": Command("operator", True),
    "function": Command("operator", True, activity=True),
    "playlist": Command("operator", True, activity=True),
    "cancel": Command("operator", True),
    "reset_timing": Command("operator", False),      # diagnostics: restarts the loop's timing statistics
    "attach_specimen": Command("operator", True),    # simulation: the specimen's zero is the pose now
    "calibrate": Command("operator", True),          # drives the paths; accepting: /api/calibration (admin)
    "calibration_import": Command("operator", True),  # a real instrument's readings of the stops, CSV
    "calibration_reject": Command("operator", True),  # as POST /api/calibration/reject; accepting: REST, admin
    "measure_stiffness": Command("operator", True),   # probes the specimen: mixed mode's first K
    "stiffness_status": Command("viewer", False, read_only=True),  # where that K comes from, the last measurement
}
# Commands whose message says which DOFs move: the target in use is read first.
_MOVES_THE_TARGET = frozenset({"step", "move"})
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


def authorize(session: Session, user: User, method: str) -> Command:
    """The command's entry in :data:`COMMANDS`; raise a :class:`CommandRefused` unless
    ``user`` may send ``method`` now."""
    if method not in COMMANDS:
        raise UnknownCommand(f"unknown command {method!r:.64}; known: {', '.join(sorted(COMMANDS))}")
    spec = COMMANDS[method]
    if not auth.has_role(user, spec.role):
        raise CommandForbidden(f"{method} needs the {spec.role} role")
    if spec.needs_control:
        try:
            control.require_control(session, user)
        except control.NotInControl as exc:
            raise CommandNeedsControl(f"{exc}: claim control first") from None
    return spec


def authorize_gateway(method: str) -> None:
    """Raise :class:`CommandForbidden` unless the gateway's role may send ``method``."""
    if method not in GATEWAY_COMMANDS:
        raise CommandForbidden(f"the gateway may not send {method!r:.64}")


def execute(session: Session, bridge, user: User, method: str, params: dict, activities=None):
    """Check, send to the worker, audit (what is not :attr:`Command.read_only`); the worker's result.

    Once the command is sent its answer is the worker's: the audit comes after,
    best effort (a failed audit write is logged, the result returned all the same).
    ``activities`` (the :class:`backend.runtime.step_store.StepStore`) records a
    started function or playlist in the run (:attr:`Command.activity`).

    Raises
    ------
    CommandRefused
        Before anything is sent.
    WorkerError, WorkerUnavailable, TimeoutError
        From the bridge.
    """
    spec = authorize(session, user, method)
    if method == "cancel":               # the worker's log and the activity's end name who, never what a client wrote
        params = {**params, "by": f"operator {user.username}"}
    before = _target_in_use(bridge) if method in _MOVES_THE_TARGET else None
    result = bridge.call(method, params)
    if spec.read_only:
        return result
    summary = describe(method, params, before)
    audit_sent(session, user, method, params, result if method in RESULT_AUDITED else None, summary=summary)
    if spec.activity and activities is not None and isinstance(result, dict):
        try:
            activities.start_activity(user, method, params, summary, float(result.get("time", 0.0)))
        except SQLAlchemyError:
            log.exception("the record of the %s started by %s failed (it runs)", method, user.username)
    return result


def _target_in_use(bridge) -> list | None:
    """The worker's Cartesian target before a motion (SI), None if it does not say."""
    try:
        return bridge.call("status", {}).get("target_pose")
    except (WorkerError, WorkerUnavailable, TimeoutError, AttributeError):
        return None


def audit_sent(session: Session, user: User, method: str, params: dict, result=None, summary: str = "") -> None:
    """Record a sent command as a ``command`` event in the open run: the message
    ``"<user>: <method> <summary>"`` (the values that matter, lab units:
    :mod:`backend.api.command_messages`), the data its full parameters (and the
    worker's ``result`` when given); log, never raise, on failure."""
    data = {"method": method, "params": params}
    if result is not None:
        data["result"] = result
    message = f"{user.username}: {method}" + (f" {summary}" if summary else "")
    try:
        audit.record(session, "command", message, user=user, run=runs.open_run(session), data=data)
    except SQLAlchemyError:
        session.rollback()
        log.exception("the audit of %s by %s failed (the command was sent)", method, user.username)
