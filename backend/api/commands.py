"""Worker commands as the API offers them: who may send each, and the audit."""

from __future__ import annotations

from sqlalchemy.orm import Session

from backend.db.models import User
from backend.services import audit, auth, control, runs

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
}


class CommandRefused(PermissionError):
    def __init__(self, code: int, message: str):
        super().__init__(message)
        self.code = code


def authorize(session: Session, user: User, method: str) -> None:
    """Raise :class:`CommandRefused` (404 unknown, 403 role, 409 control)."""
    if method not in COMMANDS:
        raise CommandRefused(404, f"unknown command {method!r}; known: {', '.join(sorted(COMMANDS))}")
    role, needs_control = COMMANDS[method]
    if not auth.has_role(user, role):
        raise CommandRefused(403, f"{method} needs the {role} role")
    if needs_control:
        try:
            control.require_control(session, user)
        except control.NotInControl as exc:
            raise CommandRefused(409, f"{exc}: claim control first") from None


def execute(session: Session, bridge, user: User, method: str, params: dict):
    """Check, send to the worker, audit (state changes only). Raises on refusal."""
    authorize(session, user, method)
    result = bridge.call(method, params)
    if method != "status":
        audit.record(session, "command", f"{user.username}: {method}", user=user, run=runs.open_run(session),
                     data={"method": method, "params": params})
    return result
