from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import ValidationError

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.runtime.bridge import WorkerUnavailable
from backend.services import audit
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig

router = APIRouter(prefix="/api/settings", tags=["settings"])


@router.get("")
def get_settings(request: Request, user: ViewerUser) -> dict:
    """The configuration in use: box preset and hand, control point, gains, tolerances, specimen."""
    return request.app.state.worker_config.model_dump(mode="json")


@router.get("/schema")
def settings_schema(user: ViewerUser) -> dict:
    return WorkerConfig.model_json_schema()


@router.put("")
def put_settings(document: dict, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """Validate and load settings into the worker (refused while it moves)."""
    try:
        config = WorkerConfig.model_validate(document)
    except ValidationError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, exc.errors(include_url=False, include_context=False)) from None
    return load_into_worker(request, session, user, config, "settings")


def load_into_worker(request: Request, session, user, config: WorkerConfig, source: str) -> dict:
    state = request.app.state
    try:
        state.bridge.call("load_config", {"config": config.model_dump(mode="json")})
    except WorkerUnavailable as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc)) from None
    except WorkerError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    state.worker_config = config
    state.settings.worker_config_path.write_text(config.model_dump_json(indent=2))
    audit.record(session, "setting-change", f"{user.username} loaded {source}", user=user,
                 data={"source": source})
    return config.model_dump(mode="json")
