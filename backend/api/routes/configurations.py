from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import ValidationError

from backend.api.deps import ControllingUser, OperatorUser, SessionDep, ViewerUser
from backend.api.routes.settings import load_into_worker
from backend.api.schemas import ConfigurationCreate, ConfigurationPublic
from backend.services import configurations
from control_worker.worker.config import WorkerConfig

router = APIRouter(prefix="/api/configurations", tags=["configurations"])


def _validated(document: dict) -> WorkerConfig:
    try:
        return WorkerConfig.model_validate(document)
    except ValidationError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, exc.errors(include_url=False, include_context=False)) from None


def _get(session, name: str, version: int | None):
    try:
        return configurations.get(session, name, version)
    except configurations.ConfigurationNotFound as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None


@router.get("", response_model=list[ConfigurationPublic])
def list_configurations(session: SessionDep, user: ViewerUser):
    return configurations.list_latest(session)


@router.post("", response_model=ConfigurationPublic, status_code=status.HTTP_201_CREATED)
def save_configuration(body: ConfigurationCreate, session: SessionDep, user: OperatorUser):
    """Save settings under a name; an existing name gets its next version."""
    document = _validated(body.document).model_dump(mode="json")
    try:
        return configurations.save(session, body.name, document, user=user, comment=body.comment)
    except configurations.InvalidConfiguration as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.post("/import", response_model=ConfigurationPublic, status_code=status.HTTP_201_CREATED)
def import_configuration(exported: dict, session: SessionDep, user: OperatorUser):
    _validated(exported.get("document", {}))
    try:
        return configurations.import_document(session, exported, user=user)
    except configurations.InvalidConfiguration as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, str(exc)) from None


@router.get("/{name}", response_model=ConfigurationPublic)
def get_configuration(name: str, session: SessionDep, user: ViewerUser, version: int | None = None):
    return _get(session, name, version)


@router.get("/{name}/versions", response_model=list[ConfigurationPublic])
def configuration_versions(name: str, session: SessionDep, user: ViewerUser):
    found = configurations.versions(session, name)
    if not found:
        raise HTTPException(status.HTTP_404_NOT_FOUND, f"no configuration {name!r}")
    return found


@router.get("/{name}/export")
def export_configuration(name: str, session: SessionDep, user: ViewerUser, version: int | None = None) -> dict:
    return configurations.export_document(_get(session, name, version))


@router.post("/{name}/load")
def load_configuration(name: str, request: Request, session: SessionDep, user: ControllingUser,
                       version: int | None = None) -> dict:
    """Load a saved configuration into the worker."""
    found = _get(session, name, version)
    return load_into_worker(request, session, user, _validated(found.document),
                            f"configuration {found.name} v{found.version}")
