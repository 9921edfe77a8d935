"""One mapping of domain exceptions to HTTP statuses and JSON-RPC 2.0 error codes.

Routes and the websocket JSON-RPC handler do not translate errors themselves:
a service or the bridge raises, and :func:`install` has registered a handler
for every class of :data:`DOMAIN_ERRORS` (HTTP), while ``/ws/commands`` calls
:func:`rpc_error` with the same table. A class not in the table is a bug: HTTP
answers 500, JSON-RPC ``-32603``, and the traceback is logged.

Validation errors (FastAPI's request validation and :class:`InvalidSettings`)
answer 422 with ``{"loc", "msg", "type"}`` per problem and never echo the
input: an input may be NaN (which JSON cannot carry), huge, or a secret.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from backend.api.commands import CommandForbidden, CommandNeedsControl, UnknownCommand
from backend.runtime.bridge import WorkerUnavailable
from backend.runtime.station import NoSuchBox
from backend.services import (auth, configurations, control, control_handover, export, hybrid_archive, invitations,
                              remote_control, runs, samples, station_steps, users, worker_settings)
from control_worker.worker.client import WorkerError

log = logging.getLogger(__name__)

# JSON-RPC 2.0 error codes; -32000..-32099 are the server's own.
METHOD_NOT_FOUND, INVALID_PARAMS, INTERNAL_ERROR = -32601, -32602, -32603
FORBIDDEN, NOT_IN_CONTROL, REFUSED, WORKER_UNAVAILABLE = -32001, -32002, -32003, -32004
NOT_FOUND = -32006

# exception class -> (HTTP status, JSON-RPC code); the most specific class of an
# exception's MRO decides.
DOMAIN_ERRORS: dict[type[Exception], tuple[int, int]] = {
    UnknownCommand: (404, METHOD_NOT_FOUND),
    CommandForbidden: (403, FORBIDDEN),
    auth.InsufficientRole: (403, FORBIDDEN),
    worker_settings.SafetyChangeNeedsAdmin: (403, FORBIDDEN),
    CommandNeedsControl: (409, NOT_IN_CONTROL),
    control.NotInControl: (409, NOT_IN_CONTROL),
    control.ControlHeld: (409, REFUSED),
    control_handover.HandoverRefused: (409, REFUSED),
    remote_control.RemoteRefused: (409, REFUSED),
    station_steps.StationRefused: (409, REFUSED),
    NoSuchBox: (404, NOT_FOUND),
    configurations.ConfigurationNotFound: (404, NOT_FOUND),
    configurations.InvalidConfiguration: (422, INVALID_PARAMS),
    configurations.ConcurrentSave: (409, REFUSED),
    runs.RunNotFound: (404, NOT_FOUND),
    runs.RunAlreadyOpen: (409, REFUSED),
    runs.NoOpenRun: (409, REFUSED),
    runs.RunNotReopenable: (409, REFUSED),
    runs.InvalidRun: (422, INVALID_PARAMS),
    hybrid_archive.HybridRunNotFound: (404, NOT_FOUND),
    hybrid_archive.HybridRunRefused: (409, REFUSED),
    hybrid_archive.InvalidHybridModel: (422, INVALID_PARAMS),
    samples.InvalidQuery: (422, INVALID_PARAMS),
    export.ExportError: (422, INVALID_PARAMS),
    export.MatSizeError: (422, INVALID_PARAMS),
    invitations.InvitationNotFound: (404, NOT_FOUND),
    invitations.InvalidInvitation: (422, INVALID_PARAMS),
    users.UserNotFound: (404, NOT_FOUND),
    users.InvalidUser: (422, INVALID_PARAMS),
    users.LastAdmin: (409, REFUSED),
    worker_settings.InvalidSettings: (422, INVALID_PARAMS),
    WorkerUnavailable: (503, WORKER_UNAVAILABLE),
    TimeoutError: (504, WORKER_UNAVAILABLE),
    WorkerError: (409, REFUSED),        # refused by the worker (its `code` names why), e.g. limits-violated
}
# Worker refusals that are the request's fault rather than a conflict with the worker's state.
_WORKER_CODES = {"invalid-params": (422, INVALID_PARAMS)}
MAX_DETAIL_ERRORS = 20
MAX_LOC_PART = 64          # characters of one location part (a key may be user-chosen)
MAX_MESSAGE = 300          # characters of one validation message


def mapping(exc: BaseException) -> tuple[int, int] | None:
    """``(HTTP status, JSON-RPC code)`` of a domain exception; None for anything else."""
    if isinstance(exc, WorkerError) and exc.code in _WORKER_CODES:
        return _WORKER_CODES[exc.code]
    for cls in type(exc).__mro__:
        if cls in DOMAIN_ERRORS:
            return DOMAIN_ERRORS[cls]
    return None


def _message(exc: BaseException) -> str:
    if isinstance(exc, TimeoutError):
        return f"the worker did not answer: {exc}"
    return str(exc)


def rpc_error(exc: BaseException) -> tuple[int, str]:
    """``(JSON-RPC error code, message)`` for any exception (internal error if not a domain one)."""
    found = mapping(exc)
    if found is None:
        log.error("unexpected error in a JSON-RPC request", exc_info=exc)
        return INTERNAL_ERROR, "internal error (logged on the server)"
    return found[1], _message(exc)


def _clip(text: str, limit: int) -> str:
    return text if len(text) <= limit else text[:limit] + "…"


def validation_details(errors) -> list[dict]:
    """``loc``, ``msg`` and ``type`` of each error (first :data:`MAX_DETAIL_ERRORS`), clipped, no input."""
    return [{"loc": [part if isinstance(part, int) else _clip(str(part), MAX_LOC_PART) for part in e["loc"]],
             "msg": _clip(str(e["msg"]), MAX_MESSAGE), "type": str(e.get("type", "value_error"))}
            for e in list(errors)[:MAX_DETAIL_ERRORS]]


async def _domain_error(request: Request, exc: Exception) -> JSONResponse:
    status, _ = mapping(exc)
    detail = validation_details(exc.errors) if isinstance(exc, worker_settings.InvalidSettings) else _message(exc)
    return JSONResponse({"detail": detail}, status_code=status)


async def _request_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse({"detail": validation_details(exc.errors())}, status_code=422)


def install(app: FastAPI) -> None:
    """Register the handlers: every :data:`DOMAIN_ERRORS` class and request validation."""
    for cls in DOMAIN_ERRORS:
        app.add_exception_handler(cls, _domain_error)
    app.add_exception_handler(RequestValidationError, _request_validation_error)
