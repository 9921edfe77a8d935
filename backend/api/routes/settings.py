from __future__ import annotations

from fastapi import APIRouter, Request

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.schemas import JsonObject
from backend.services import worker_settings
from control_worker.geometry import PRESETS
from control_worker.worker.config import WorkerConfig

router = APIRouter(prefix="/api/settings", tags=["settings"])


@router.get("")
def get_settings(request: Request, user: ViewerUser) -> dict:
    """The configuration in use: box preset and hand, control point, gains, tolerances, limits, specimen."""
    return request.app.state.worker_config.model_dump(mode="json")


@router.get("/schema")
def settings_schema(user: ViewerUser) -> dict:
    """The configuration's JSON schema; each box ``preset`` lists the presets it may name
    (``control_worker.geometry.PRESETS``: the settings page offers them as a choice)."""
    schema = WorkerConfig.model_json_schema()
    for model in schema.get("$defs", {}).values():
        preset = model.get("properties", {}).get("preset")
        if preset is not None and preset.get("type") == "string":
            preset["enum"] = list(PRESETS)
    return schema


@router.get("/limits")
def limits_in_force(request: Request, user: ViewerUser) -> dict:
    """The limits in force (SI units): the configuration's ``limits``, or its box preset's defaults."""
    return request.app.state.worker_config.limit_settings().model_dump(mode="json")


@router.put("")
def put_settings(document: JsonObject, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """Validate and load settings into the worker (refused while it moves; limits and watchdog: admins only)."""
    state = request.app.state
    state.worker_config = worker_settings.load_into_worker(
        session, state.bridge, user, state.worker_config, worker_settings.validate(document), "settings",
        state.settings.worker_config_path)
    return state.worker_config.model_dump(mode="json")
