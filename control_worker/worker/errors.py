"""What a command handler raises when it refuses, and how a refusal is coded."""

from __future__ import annotations

from pydantic import ValidationError

from control_worker.control.step_runner import ControllerBusy, ControllerStopped, PressureInterlock
from control_worker.kinematics import KinematicsError
from control_worker.limits import LimitViolation


class CommandError(RuntimeError):
    """A command refused: bad parameters, or unsafe in the present state."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code



def error_code(exc: Exception) -> str:
    """A stable code for a refusal (the message says the rest)."""
    for kind, code in ((LimitViolation, "limit"), (PressureInterlock, "interlock"),
                       (ControllerBusy, "busy"), (ControllerStopped, "stopped"),
                       (KinematicsError, "kinematics"), (ValueError, "invalid-params")):
        if isinstance(exc, kind):
            return code
    return "refused"


def short(exc: ValidationError) -> str:
    return "; ".join(f"{'.'.join(map(str, e['loc'])) or 'params'}: {e['msg']}" for e in exc.errors())

