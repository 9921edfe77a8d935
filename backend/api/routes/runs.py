"""Runs: start, stop, reopen; a run's steps, activities and continuous data, and its exports
(CSV and JSON of its steps; MATLAB and HDF5 of its steps and every sample:
:mod:`backend.services.export`).

A station run holds every box's steps and samples: the steps and samples routes take
``box`` (A, B or C) for one box's, and answer every box's without it; the exports hold
every box.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response, status
from fastapi.responses import FileResponse, StreamingResponse
from sqlalchemy.orm import sessionmaker

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.export_files import export_response
from backend.api.schemas import (MAX_ID, ActivityPublic, RunPublic, RunStart, RunStop, SamplesPublic, StationFilter,
                                 StepPagePublic, StepPublic)
from backend.db.session import station_of
from backend.services import activities, configurations, runs, samples, steps
from backend.services.paging import MAX_PAGE

router = APIRouter(prefix="/api/runs", tags=["runs"])

RunId = Annotated[int, Path(ge=0, le=MAX_ID)]
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE)]
Seconds = Annotated[float, Query(allow_inf_nan=False)]
Box = Annotated[str | None, Query(pattern="^[ABC]$")]


class BoxStepPublic(StepPublic):
    """A step of a station run: the box that journaled it, and its station step."""

    box: str                        # the station's box, "A" for a one-box run's
    station_step: int | None        # the station step it belongs to, shared by its boxes' records


class BoxStepPagePublic(StepPagePublic):
    """A page of a run's steps, with the boxes the run holds steps or samples of."""

    items: list[BoxStepPublic]
    boxes: list[str]


@router.get("", response_model=list[RunPublic])
def list_runs(session: SessionDep, user: ViewerUser, offset: Offset = 0, limit: Limit = 100,
              station: StationFilter = None):
    """Newest first: this station's runs (a lab's shared database holds every station's),
    another station's with ``station``, or every station's with ``station=all``."""
    return runs.list_runs(session, offset, limit, station=runs.chosen_station(session, station))


@router.get("/stations")
def list_stations(session: SessionDep, user: ViewerUser) -> dict:
    """This station's name and every station with runs in the database."""
    return {"this": station_of(session), "stations": sorted({station_of(session), *runs.stations(session)})}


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
    (``backend.runtime.archive``): every box's of a station; nothing without a worker's archive."""
    state = request.app.state
    station = getattr(state, "station", None)
    archives = ([box.archive for box in station.boxes.values()] if station is not None
                else [getattr(state, "archive", None)])
    for archive in archives:
        if archive is not None:
            archive.flush()


@router.get("/{run_id}", response_model=RunPublic)
def get_run(run_id: RunId, session: SessionDep, user: ViewerUser):
    return runs.get_run(session, run_id)


@router.get("/{run_id}/steps", response_model=BoxStepPagePublic)
def list_steps(run_id: RunId, session: SessionDep, user: ViewerUser, offset: Offset = 0, limit: Limit = 100,
               box: Box = None):
    """A page of the run's steps (``box``'s only, if given; ``total`` counts those), oldest
    first, and ``boxes``, the boxes the run holds steps or samples of."""
    runs.get_run(session, run_id)
    page = steps.list_steps(session, run_id, offset, limit, box=box)
    return BoxStepPagePublic(total=page.total, offset=offset, limit=limit, boxes=page.boxes,
                             items=[BoxStepPublic.model_validate(s) for s in page.items])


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
                t_to: Seconds = 1e12, max_points: MaxPoints = 2000, method: SampleMethod = "minmax",
                box: Box = None):
    """The continuous archive in a time window (s), decimated to ``max_points`` rows;
    ``units`` the SI unit of each column ("" for a code). ``box``: that box's columns; without
    it a station run's boxes on one time axis, each box's columns prefixed ("B.stroke.X1")."""
    runs.get_run(session, run_id)
    window = samples.query(session, run_id, t_from, t_to, max_points, method, box=box)
    rows = [[v if math.isfinite(v) else None for v in row] for row in window.rows.tolist()]  # NaN, ±inf: null
    return SamplesPublic(columns=window.columns, units=[samples.column_unit(c) for c in window.columns],
                         rows=rows, decimation=window.decimation)


@router.get("/{run_id}/samples.csv")
def export_samples(run_id: RunId, request: Request, session: SessionDep, user: ViewerUser, t_from: Seconds = 0.0,
                   t_to: Seconds = 1e12, max_points: MaxPoints = 100_000, method: SampleMethod = "stride",
                   box: Box = None) -> StreamingResponse:
    """The continuous archive of a window as CSV, SI units in the header ("stroke.X1 [m]");
    real samples (every k-th, ``stride``) by default, at most ``max_points`` rows; every
    box of a station run ("A.stroke.X1 [m]", ...) unless ``box`` names one. Streamed as
    the chunks are read."""
    runs.get_run(session, run_id)
    samples.check_query(max_points, method, t_from, t_to)        # refused before the answer starts
    name = f"run-{run_id}-samples-{t_from:g}-{min(t_to, 1e9):g}{'' if box is None else '-' + box}.csv"
    pieces = _samples_csv(request.app.state.sessionmaker, run_id, t_from, t_to, max_points, method, box)
    return StreamingResponse(pieces, media_type="text/csv",
                             headers={"Content-Disposition": f'attachment; filename="{name}"'})


def _samples_csv(make_session: sessionmaker, *window) -> Iterator[str]:
    """:func:`backend.services.samples.csv_text` of ``window`` on a session of its own, open
    while the body is sent (the route's closes when the route returns, before that)."""
    with make_session() as session:
        yield from samples.csv_text(session, *window)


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


@router.get("/{run_id}/export.mat")
def export_mat(run_id: RunId, request: Request, session: SessionDep, user: ViewerUser) -> FileResponse:
    """The run's steps and every continuous sample as a MATLAB v5 MAT-file (``run``,
    ``steps``, ``samples`` and ``units`` structs; 422 for a variable over the format's 2 GiB)."""
    return export_response(request, session, run_id, "mat")


@router.get("/{run_id}/export.h5")
def export_h5(run_id: RunId, request: Request, session: SessionDep, user: ViewerUser) -> FileResponse:
    """The run's steps and every continuous sample as HDF5 (``/run-<id>/steps``, ``samples``;
    a station run's ``samples/A``, ``samples/B``, ...; units as each dataset's attribute)."""
    return export_response(request, session, run_id, "h5")
