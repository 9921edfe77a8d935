from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request, status

from backend.api.deps import ControllingUser, OperatorUser, SessionDep, ViewerUser
from backend.api.schemas import MAX_ID, ConfigurationCreate, ConfigurationExport, ConfigurationPublic
from backend.services import configurations, worker_settings

router = APIRouter(prefix="/api/configurations", tags=["configurations"])

NamePath = Annotated[str, Path(max_length=configurations.MAX_NAME_LENGTH)]
VersionQuery = Annotated[int | None, Query(ge=1, le=MAX_ID)]


@router.get("", response_model=list[ConfigurationPublic])
def list_configurations(session: SessionDep, user: ViewerUser):
    return configurations.list_latest(session)


@router.post("", response_model=ConfigurationPublic, status_code=status.HTTP_201_CREATED)
def save_configuration(body: ConfigurationCreate, session: SessionDep, user: OperatorUser):
    """Save settings under a name; an existing name gets its next version."""
    document = worker_settings.validate(body.document).model_dump(mode="json")
    return configurations.save(session, body.name, document, user=user, comment=body.comment)


@router.post("/import", response_model=ConfigurationPublic, status_code=status.HTTP_201_CREATED)
def import_configuration(exported: ConfigurationExport, session: SessionDep, user: OperatorUser):
    """Save an exported configuration as the next version of its name, like a save: the name
    checked as for a save, the document validated and stored as the validation completed it."""
    configurations.check_name(exported.name)
    document = worker_settings.validate(exported.document).model_dump(mode="json")
    return configurations.import_document(session, {**exported.model_dump(mode="json"), "document": document},
                                          user=user)


@router.get("/{name}", response_model=ConfigurationPublic)
def get_configuration(name: NamePath, session: SessionDep, user: ViewerUser, version: VersionQuery = None):
    return configurations.get(session, name, version)


@router.get("/{name}/versions", response_model=list[ConfigurationPublic])
def configuration_versions(name: NamePath, session: SessionDep, user: ViewerUser):
    found = configurations.versions(session, name)
    if not found:
        raise configurations.ConfigurationNotFound(f"no configuration {name!r}")
    return found


@router.get("/{name}/diff")
def configuration_diff(name: NamePath, session: SessionDep, user: ViewerUser, a: VersionQuery = None,
                       b: VersionQuery = None) -> dict:
    """What differs from version ``a`` to version ``b`` of ``name`` (default: the latest,
    and the one before it): ``{"name", "a", "b", "changes": [{"path", "a", "b"}]}``
    (:func:`backend.services.configurations.diff_documents`)."""
    second = configurations.get(session, name, b)
    first = configurations.get(session, name, a if a is not None else max(1, second.version - 1))
    return {"name": name, "a": first.version, "b": second.version,
            "changes": configurations.diff_documents(first.document, second.document)}


@router.get("/{name}/export")
def export_configuration(name: NamePath, session: SessionDep, user: ViewerUser,
                         version: VersionQuery = None) -> dict:
    return configurations.export_document(configurations.get(session, name, version))


@router.post("/{name}/load")
def load_configuration(name: NamePath, request: Request, session: SessionDep, user: ControllingUser,
                       version: VersionQuery = None,
                       box: Annotated[Literal["A", "B", "C"], Query(description="the station's box")] = "A") -> dict:
    """Load a saved configuration into a box's worker (box A, the one box, by default; one that
    changes limits or the watchdog: admins only)."""
    target = request.app.state.station.box(box)
    found = configurations.get(session, name, version)
    where = "" if box == "A" else f" on box {box}"
    target.worker_config = worker_settings.load_into_worker(
        session, target.bridge, user, target.worker_config, worker_settings.validate(found.document),
        f"configuration {found.name} v{found.version}{where}", target.paths.config_path)
    return target.worker_config.model_dump(mode="json")
