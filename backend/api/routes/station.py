"""The station: its overview, station steps, the station e-stop and reset, the hold-all
policy, and each box's commands.

``/api/commands/...`` and every one-box route act on box A (a station of one is today's
box); ``/api/boxes/{box}/commands/{method}`` sends any command of the same table to one box
(the e-stop by its own path, :mod:`backend.api.estop`). One holder controls the whole
station: one specimen, one operator moving it.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Body, Path, Request
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from backend.api.commands import authorize, execute
from backend.api.deps import AdminUser, ControllingUser, CurrentUser, OperatorUser, SessionDep
from backend.api.schemas import CommandResult, JsonObject
from backend.services import audit, control, runs, worker_settings
from backend.services.station_steps import StationRefused
from control_worker.geometry import DOF_NAMES

router = APIRouter(prefix="/api", tags=["station"])
BoxId = Literal["A", "B", "C"]
Dof = Literal["x", "y", "z", "rx", "ry", "rz"]
Six = tuple[float, float, float, float, float, float]
assert tuple(Dof.__args__) == tuple(DOF_NAMES)     # noqa: S101 - the literal is the DOF names


class StationStepBody(BaseModel):
    """A station step: a target per box (SI: m, rad; N, N·m on load DOFs), in each box's own
    frame or the station's, and the DOFs of each box in load control."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    targets: dict[BoxId, Six] = Field(min_length=1, max_length=3)
    frame: Literal["box", "station"] = "box"
    load_axes: dict[BoxId, list[Dof]] = Field(default_factory=dict, max_length=3)
    settings: JsonObject | None = Field(None, description="ramp-hold settings for every box's ramps (within "
                                                          "each box's configuration)")


class HoldAllBody(BaseModel):
    model_config = ConfigDict(extra="forbid")

    hold_all: bool = Field(strict=True)


def _station(request: Request):
    return request.app.state.station


def _box(request: Request, box_id: str):
    return _station(request).box(box_id)


@router.get("/station")
def station_overview(request: Request, session: SessionDep, user: CurrentUser) -> dict:
    """The station's layout (boxes, placements, the shared specimen, the hold-all policy), each
    box's state, who holds control, and the station clock's tick (several boxes on the
    real-time clock; otherwise null)."""
    station = _station(request)
    holder = control.holder(session)
    return {**station.summary(), "tick": station.tick_now(),
            "holder": None if holder is None else holder.username,
            "box_states": station.box_states()}


@router.post("/station/step")
def station_step(request: Request, session: SessionDep, user: OperatorUser,
                       body: Annotated[StationStepBody, Body()]) -> dict:
    """A station step: checked on every box before anything moves, started on one tick of the
    station clock, ended when every box has (mixed mode across boxes with ``load_axes``).
    The holder of control only; refused (409) naming the box, every box holding."""
    authorize(session, user, "step")
    state = request.app.state
    result = state.station_steps.run({b: list(t) for b, t in body.targets.items()}, body.frame,
                                     {b: list(a) for b, a in body.load_axes.items()}, body.settings,
                                     f"operator {user.username}")
    audit.record(session, "command", f"{user.username}: station step {result.number} "
                 f"({', '.join(sorted(body.targets))})", user=user, run=runs.open_run(session),
                 data={"method": "station_step", "params": body.model_dump(mode="json"),
                       "converged": result.converged, "iterations": result.iterations})
    return result.to_dict()


@router.put("/station/hold-all")
def set_hold_all(request: Request, session: SessionDep, user: AdminUser,
                 body: Annotated[HoldAllBody, Body()]) -> dict:
    """Whether a box's e-stop, trip or fault holds every box (on by default: one specimen).
    An admin only; audited."""
    station = _station(request)
    if station.link is None:
        raise StationRefused("a station of one box has no other box to hold")
    before = station.link.hold_all
    station.set_hold_all(body.hold_all)
    audit.record(session, "settings", f"{user.username}: station hold-all {before} → {body.hold_all}",
                 user=user, run=runs.open_run(session), data={"hold_all": {"from": before, "to": body.hold_all}})
    return {"hold_all": station.link.hold_all}


@router.get("/station/document")
def station_document(request: Request, user: CurrentUser) -> dict:
    """The whole station document in force (every box's worker configuration, the placements,
    the shared specimen, the policy): what ``serve --station`` takes."""
    return _station(request).full_document().model_dump(mode="json")


@router.get("/boxes/{box_id}/settings")
def box_settings(box_id: BoxId, request: Request, user: CurrentUser) -> dict:
    """Box ``box_id``'s worker configuration in use (``/api/settings`` is box A's)."""
    return _box(request, box_id).worker_config.model_dump(mode="json")


@router.get("/boxes/{box_id}/settings/limits")
def box_limits(box_id: BoxId, request: Request, user: CurrentUser) -> dict:
    """Box ``box_id``'s limits in force (SI; ``/api/settings/limits`` is box A's)."""
    return _box(request, box_id).worker_config.limit_settings().model_dump(mode="json")


@router.put("/boxes/{box_id}/settings")
def put_box_settings(box_id: BoxId, document: JsonObject, request: Request, session: SessionDep,
                     user: ControllingUser) -> dict:
    """Validate and load box ``box_id``'s settings into its worker, as ``PUT /api/settings`` does
    for box A (refused while it moves; limits and watchdog: admins only)."""
    box = _box(request, box_id)
    box.worker_config = worker_settings.load_into_worker(
        session, box.bridge, user, box.worker_config, worker_settings.validate(document),
        f"box {box_id} settings", box.paths.config_path)
    return box.worker_config.model_dump(mode="json")


@router.post("/boxes/{box_id}/commands/{method}", response_model=CommandResult)
async def box_command(box_id: BoxId, method: Annotated[str, Path(max_length=64)], request: Request,
                      session: SessionDep, user: CurrentUser,
                      params: Annotated[JsonObject | None, Body()] = None) -> CommandResult:
    """A command to one box of the station (the table of ``/api/commands``; its e-stop and fault
    reset take the e-stop's own path, :mod:`backend.api.estop`)."""
    box = _box(request, box_id)
    return CommandResult(result=await run_in_threadpool(
        execute, session, box.bridge, user, method, params or {}, activities=box.step_store))
