from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Body, Path, Request

from backend.api.commands import execute
from backend.api.deps import CurrentUser, SessionDep
from backend.api.schemas import CommandResult, JsonObject

router = APIRouter(prefix="/api/commands", tags=["commands"])
MAX_METHOD_LENGTH = 64


@router.post("/{method}", response_model=CommandResult)
def command(method: Annotated[str, Path(max_length=MAX_METHOD_LENGTH)], request: Request, session: SessionDep,
            user: CurrentUser, params: Annotated[JsonObject | None, Body()] = None):
    """Send a command to the worker (the same set as the websocket's JSON-RPC).

    Refusals (:mod:`backend.api.errors`): unknown 404, role 403, control 409,
    malformed parameters 422, any other worker refusal 409, worker away 503,
    no answer 504.
    """
    return CommandResult(result=execute(session, request.app.state.bridge, user, method, params or {},
                                        activities=request.app.state.step_store))
