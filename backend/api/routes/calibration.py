"""The worker's calibration: its pending result, and an admin's accept or reject.

Starting one is the worker command ``calibrate`` (``/api/commands/calibrate``,
an operator in control); rejecting is also the command ``calibration_reject``
(REST or JSON-RPC, an operator in control), accepting only this route's
``/accept`` (an admin in control: it writes a configuration version).
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field

from backend.api.deps import AdminUser, OperatorUser, SessionDep, ViewerUser
from backend.api.schemas import ConfigurationPublic
from backend.services import calibration, configurations
from control_worker.calibration.sensitivity import default_paths

router = APIRouter(prefix="/api/calibration", tags=["calibration"])


class CalibrationAccept(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, max_length=configurations.MAX_NAME_LENGTH,
                      description="the configuration that gets a new version with the calibration")


class CalibrationAccepted(BaseModel):
    configuration: ConfigurationPublic
    config: dict


@router.get("")
def calibration_status(request: Request, user: ViewerUser) -> dict:
    """The worker's calibration: ``state`` none, running or pending (with its tables)."""
    return request.app.state.bridge.call("calibration_status", {})


@router.get("/paths")
def table_paths(request: Request, user: ViewerUser) -> dict:
    """Table 4.1's stroke paths δl^(k) scaled to the box in use, m (the default of ``calibrate``)."""
    return {"paths_m": default_paths(request.app.state.worker_config.geometry()).tolist()}


@router.post("/accept", response_model=CalibrationAccepted)
def accept_calibration(body: CalibrationAccept, request: Request, session: SessionDep, user: AdminUser):
    """Write the pending calibration into a new version of ``name`` and load it (admin in control)."""
    state = request.app.state
    state.worker_config, saved = calibration.accept(session, state.bridge, user, state.worker_config, body.name,
                                                    state.settings.worker_config_path)
    return CalibrationAccepted(configuration=ConfigurationPublic.model_validate(saved),
                               config=state.worker_config.model_dump(mode="json"))


@router.post("/reject")
def reject_calibration(request: Request, session: SessionDep, user: OperatorUser) -> dict:
    """Discard the pending calibration (an operator in control, as the JSON-RPC
    ``calibration_reject``): nothing on the box changes."""
    return calibration.reject(session, request.app.state.bridge, user)
