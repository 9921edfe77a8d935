from __future__ import annotations

from fastapi import APIRouter, HTTPException, Query, Request, Response, status

from backend.api.deps import OperatorUser, SessionDep, ViewerUser
from backend.api.schemas import RunPublic, RunStart, RunStop, SamplesPublic, StepPagePublic, StepPublic
from backend.services import configurations, runs, samples, steps

router = APIRouter(prefix="/api/runs", tags=["runs"])


def _run(session, run_id: int):
    try:
        return runs.get_run(session, run_id)
    except runs.RunNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None


@router.get("", response_model=list[RunPublic])
def list_runs(session: SessionDep, user: ViewerUser, offset: int = Query(0, ge=0),
              limit: int = Query(100, ge=1, le=1000)):
    return runs.list_runs(session, offset, limit)


@router.post("", response_model=RunPublic, status_code=status.HTTP_201_CREATED)
def start_run(body: RunStart, request: Request, session: SessionDep, user: OperatorUser):
    """Open a run with a snapshot of its configuration (the settings in use by default)."""
    configuration_id = None
    snapshot = request.app.state.worker_config.model_dump(mode="json")
    if body.configuration_name is not None:
        try:
            found = configurations.get(session, body.configuration_name, body.configuration_version)
        except configurations.ConfigurationNotFound as exc:
            raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
        snapshot, configuration_id = found.document, found.id
    if body.specimen_name is not None and len(body.specimen_name) > runs.MAX_SPECIMEN_NAME_LENGTH:
        # Refused before anything changes: the implicit run stays open.
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT,
                            f"a specimen name has at most {runs.MAX_SPECIMEN_NAME_LENGTH} characters")
    request.app.state.runtime.close_implicit_run(session)
    try:
        return runs.start_run(session, user, snapshot, body.specimen_notes,
                              configuration_id=configuration_id, specimen_name=body.specimen_name)
    except runs.RunAlreadyOpen as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.post("/stop", response_model=RunPublic)
def stop_run(body: RunStop, session: SessionDep, user: OperatorUser):
    try:
        return runs.stop_run(session, body.exit_status, body.reason, user=user)
    except runs.NoOpenRun as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


@router.get("/{run_id}", response_model=RunPublic)
def get_run(run_id: int, session: SessionDep, user: ViewerUser):
    return _run(session, run_id)


@router.get("/{run_id}/steps", response_model=StepPagePublic)
def list_steps(run_id: int, session: SessionDep, user: ViewerUser, offset: int = Query(0, ge=0),
               limit: int = Query(100, ge=1, le=1000)):
    _run(session, run_id)
    page = steps.list_steps(session, run_id, offset, limit)
    return StepPagePublic(total=page.total, offset=offset, limit=limit,
                          items=[StepPublic.model_validate(s) for s in page.items])


@router.get("/{run_id}/samples", response_model=SamplesPublic)
def get_samples(run_id: int, session: SessionDep, user: ViewerUser, t_from: float = 0.0,
                t_to: float = 1e12, max_points: int = Query(2000, ge=2, le=100_000),
                method: str = Query("minmax", pattern="^(minmax|stride)$")):
    """The continuous archive in a time window, decimated to ``max_points`` rows."""
    _run(session, run_id)
    try:
        window = samples.query(session, run_id, t_from, t_to, max_points, method)
    except ValueError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None
    rows = [[None if v != v else v for v in row] for row in window.rows.tolist()]   # NaN -> null
    return SamplesPublic(columns=window.columns, rows=rows, decimation=window.decimation)


@router.get("/{run_id}/export.csv")
def export_csv(run_id: int, session: SessionDep, user: ViewerUser) -> Response:
    """The run's steps with the original manager's columns (SI units)."""
    _run(session, run_id)
    return Response(steps.export_csv(session, run_id), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="run-{run_id}.csv"'})


@router.get("/{run_id}/export.json")
def export_json(run_id: int, session: SessionDep, user: ViewerUser) -> Response:
    _run(session, run_id)
    return Response(steps.export_json(session, run_id), media_type="application/json",
                    headers={"Content-Disposition": f'attachment; filename="run-{run_id}.json"'})
