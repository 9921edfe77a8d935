from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status

from backend.api.commands import CommandRefused, execute
from backend.api.deps import CurrentUser, SessionDep
from backend.api.schemas import CommandResult
from backend.runtime.bridge import WorkerUnavailable
from control_worker.worker.client import WorkerError

router = APIRouter(prefix="/api/commands", tags=["commands"])


@router.post("/{method}", response_model=CommandResult)
def command(method: str, request: Request, session: SessionDep, user: CurrentUser,
            params: dict | None = None):
    """Send a command to the worker (the same set as the websocket's JSON-RPC)."""
    try:
        return CommandResult(result=execute(session, request.app.state.bridge, user, method, params or {}))
    except CommandRefused as exc:
        raise HTTPException(exc.code, str(exc)) from None
    except WorkerUnavailable as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None
    except TimeoutError as exc:
        raise HTTPException(status.HTTP_504_GATEWAY_TIMEOUT, f"the worker did not answer: {exc}") from None
    except WorkerError as exc:
        # malformed parameters are the request's fault (422, as for validation);
        # anything else the worker refused is a conflict with its state (409)
        code = status.HTTP_422_UNPROCESSABLE_CONTENT if exc.code == "invalid-params" else status.HTTP_409_CONFLICT
        raise HTTPException(code, str(exc)) from None
