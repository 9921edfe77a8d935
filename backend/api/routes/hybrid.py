"""Hybrid simulation runs: the examples, the runs, their actions and steps.

Viewers read; creating a run and its actions (start, pause, resume, abort) need an
operator or admin holding control, like the other motion commands. Everything is
audited by the services (:mod:`backend.services.hybrid_archive`,
:mod:`backend.services.hybrid_runs`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, status
from fastapi.responses import FileResponse
from pydantic import BaseModel

from backend.api.deps import ControllingUser, SessionDep, ViewerUser
from backend.api.export_files import export_response
from backend.api.schemas import MAX_ID, JsonObject, StationFilter
from backend.services import hybrid_archive, runs
from backend.services.paging import MAX_PAGE

router = APIRouter(prefix="/api/hybrid", tags=["hybrid"])

HybridRunId = Annotated[int, Path(ge=0, le=MAX_ID)]
Offset = Annotated[int, Query(ge=0, le=MAX_ID)]
Limit = Annotated[int, Query(ge=1, le=MAX_PAGE)]


class HybridRunCreate(BaseModel):
    model: JsonObject


def _engine(request: Request):
    return request.app.state.hybrid_runs


@router.get("/examples")
def list_examples(user: ViewerUser) -> list[dict]:
    """The shipped examples (``examples/hybrid/*/model.json``), their paths absolute."""
    return hybrid_archive.examples()


@router.post("/runs", status_code=status.HTTP_201_CREATED)
def create_run(body: HybridRunCreate, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """A new run of the posted model (validated: 422 with the reason), status ``created``."""
    model = hybrid_archive.parse_document(body.model, request.app.state.settings.data_dir)
    run = hybrid_archive.create_run(session, user, model)
    return _engine(request).view(session, run.id)


@router.get("/runs")
def list_runs(request: Request, session: SessionDep, user: ViewerUser, offset: Offset = 0,
              limit: Limit = 100, station: StationFilter = None) -> list[dict]:
    """Newest first: this station's, another station's (``station``) or every station's (``all``)."""
    chosen = runs.chosen_station(session, station)
    return [_engine(request).view(session, run.id)
            for run in hybrid_archive.list_runs(session, offset, limit, station=chosen)]


@router.get("/runs/{hybrid_run_id}")
def get_run(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ViewerUser) -> dict:
    return _engine(request).view(session, hybrid_run_id)


@router.get("/runs/{hybrid_run_id}/model")
def get_model(hybrid_run_id: HybridRunId, session: SessionDep, user: ViewerUser) -> dict:
    """The model document saved with the run."""
    return hybrid_archive.get_run(session, hybrid_run_id).model


@router.get("/runs/{hybrid_run_id}/steps")
def list_steps(hybrid_run_id: HybridRunId, session: SessionDep, user: ViewerUser,
               after: Annotated[int | None, Query(ge=-1, le=MAX_ID)] = None, limit: Limit = 100) -> dict:
    """Committed step records (``StepRecord.to_dict()``) with an index above ``after``, in
    index order; ``next`` is the index to ask ``after`` next time (the last one given)."""
    hybrid_archive.get_run(session, hybrid_run_id)
    items = hybrid_archive.list_steps(session, hybrid_run_id, after, limit)
    return {"items": items, "next": items[-1]["index"] if items else after}


@router.get("/runs/{hybrid_run_id}/export.mat")
def export_mat(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ViewerUser) -> FileResponse:
    """The run's model response (its committed steps) as a MATLAB v5 MAT-file (``run``,
    ``response`` and ``units`` structs)."""
    return export_response(request, session, hybrid_run_id, "mat", hybrid=True)


@router.get("/runs/{hybrid_run_id}/export.h5")
def export_h5(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ViewerUser) -> FileResponse:
    """The run's model response as HDF5 (``/hybrid-run-<id>/response``, units as attributes)."""
    return export_response(request, session, hybrid_run_id, "h5", hybrid=True)


@router.post("/runs/{hybrid_run_id}/start")
def start_run(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    return _engine(request).start(session, user, hybrid_run_id)


@router.post("/runs/{hybrid_run_id}/pause")
def pause_run(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """The step in progress finishes, then the run holds (status ``paused``)."""
    return _engine(request).pause(session, user, hybrid_run_id)


@router.post("/runs/{hybrid_run_id}/resume")
def resume_run(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """A paused run goes on; an interrupted or halted one is rebuilt from its last committed step,
    its boxes brought back to where that step left them first."""
    return _engine(request).resume(session, user, hybrid_run_id)


@router.post("/runs/{hybrid_run_id}/abort")
def abort_run(hybrid_run_id: HybridRunId, request: Request, session: SessionDep, user: ControllingUser) -> dict:
    """The run ends; the box holds where it is."""
    return _engine(request).abort(session, user, hybrid_run_id)
