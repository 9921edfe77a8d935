from __future__ import annotations

import math
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response, status

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.schemas import (MAX_ID, ActivityPublic, RunPublic, RunStart, RunStop, SamplesPublic, StepPagePublic,
                                 StepPublic)
from backend.services import activities, configurations, runs, samples, steps
from backend.services.paging import MAX_PAGE

router = APIRouter(prefix="/api/runs", tags=["runs"])

RunId = Annotated[int, Path(ge=0, le=MAX_ID)]
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE)]
Seconds = Annotated[float, Query(allow_inf_nan=False)]


@router.get("", response_model=list[RunPublic])
def list_runs(session: SessionDep, user: ViewerUser, offset: Offset = 0, limit: Limit = 100):
    return runs.list_runs(session, offset, limit)


@router.post("", response_model=RunPublic, status_code=status.HTTP_201_CREATED)
def start_run(body: RunStart, request: Request, session: SessionDep, user: ControllingUser):
    """Open a run with a snapshot of its configuration (the settings in use by default); needs control."""
    configuration_id = None
    snapshot = request.app.state.worker_config.model_dump(mode="json")
    if body.configuration_name is not None:
        found = configurations.get(session, body.configuration_name, body.configuration_version)
        snapshot, configuration_id = found.document, found.id
    _flush_archive(request)
    runs.close_implicit_run(session)
    return runs.start_run(session, user, snapshot, body.specimen_notes,
                          configuration_id=configuration_id, specimen_name=body.specimen_name)


@router.post("/stop", response_model=RunPublic)
def stop_run(body: RunStop, request: Request, session: SessionDep, user: ControllingUser):
    """Close the open run; needs control (nobody stops the holder's run behind their back)."""
    _flush_archive(request)
    return runs.stop_run(session, body.exit_status, body.reason, user=user)


@router.post("/{run_id}/reopen", response_model=RunPublic)
def reopen_run(run_id: RunId, request: Request, session: SessionDep, user: ControllingUser):
    """Reopen a run a restart closed as interrupted (409 if it was not, or another run
    is open); needs control, like starting one."""
    _flush_archive(request)
    return runs.reopen_run(session, run_id, user)


def _flush_archive(request: Request) -> None:
    """The continuous data up to now into the run open now, before a run starts or stops
    (``backend.runtime.archive``); nothing without a worker's archive."""
    archive = getattr(request.app.state, "archive", None)
    if archive is not None:
        archive.flush()


@router.get("/{run_id}", response_model=RunPublic)
def get_run(run_id: RunId, session: SessionDep, user: ViewerUser):
    return runs.get_run(session, run_id)


@router.get("/{run_id}/steps", response_model=StepPagePublic)
def list_steps(run_id: RunId, session: SessionDep, user: ViewerUser, offset: Offset = 0, limit: Limit = 100):
    runs.get_run(session, run_id)
    page = steps.list_steps(session, run_id, offset, limit)
    return StepPagePublic(total=page.total, offset=offset, limit=limit,
                          items=[StepPublic.model_validate(s) for s in page.items])


@router.get("/{run_id}/activities", response_model=list[ActivityPublic])
def list_activities(run_id: RunId, session: SessionDep, user: ViewerUser):
    """The run's function-generator tests and playlists, oldest first: parameters, start
    and end (outcome), the continuous data window ``t_start``..``t_end`` (controller
    clock, s) and how many of the run's steps were part of each."""
    return [ActivityPublic.model_validate(activity).model_copy(update={"steps": count})
            for activity, count in activities.list_activities(session, run_id)]


SampleMethod = Annotated[str, Query(pattern="^(minmax|stride)$")]
MaxPoints = Annotated[int, Query(ge=2, le=100_000)]


@router.get("/{run_id}/samples", response_model=SamplesPublic)
def get_samples(run_id: RunId, session: SessionDep, user: ViewerUser, t_from: Seconds = 0.0,
                t_to: Seconds = 1e12, max_points: MaxPoints = 2000, method: SampleMethod = "minmax"):
    """The continuous archive in a time window (s), decimated to ``max_points`` rows;
    ``units`` the SI unit of each column ("" for a code)."""
    runs.get_run(session, run_id)
    window = samples.query(session, run_id, t_from, t_to, max_points, method)
    rows = [[v if math.isfinite(v) else None for v in row] for row in window.rows.tolist()]  # NaN, ±inf: null
    return SamplesPublic(columns=window.columns, units=[samples.column_unit(c) for c in window.columns],
                         rows=rows, decimation=window.decimation)


@router.get("/{run_id}/samples.csv")
def export_samples(run_id: RunId, session: SessionDep, user: ViewerUser, t_from: Seconds = 0.0,
                   t_to: Seconds = 1e12, max_points: MaxPoints = 100_000, method: SampleMethod = "stride") -> Response:
    """The continuous archive of a window as CSV, SI units in the header ("stroke.X1 [m]");
    real samples (every k-th, ``stride``) by default, at most ``max_points`` rows."""
    runs.get_run(session, run_id)
    window = samples.query(session, run_id, t_from, t_to, max_points, method)
    name = f"run-{run_id}-samples-{t_from:g}-{min(t_to, 1e9):g}.csv"
    return Response(samples.to_csv(window), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})


@router.get("/{run_id}/export.csv")
def export_csv(run_id: RunId, session: SessionDep, user: ViewerUser) -> Response:
    """The run's steps with the original manager's columns, units in the header ("Dx [m]")."""
    runs.get_run(session, run_id)
    return Response(steps.export_csv(session, run_id), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'})


@router.get("/{run_id}/export.json")
def export_json(run_id: RunId, session: SessionDep, user: ViewerUser) -> Response:
    """The run and its steps as journaled (SI), with a ``units`` map of the record fields."""
    runs.get_run(session, run_id)
    return Response(steps.export_json(session, run_id), media_type="application/json",
                    headers={"Content-Disposition": f'attachment; filename="run-{run_id}.json"'})
