"""Hybrid runs in the database: the model document, the status, every committed step.

A hybrid run keeps the validated model document it was created with (paths
absolute; at the start, the control-point stiffness each experimental site
reported is written in as its ``initial_stiffness``, so the saved model is the
model as run and a resume builds the same K^I), its status, and after each
committed step that step's ``StepRecord`` (``hybrid_steps``) and the
coordinator's state (``hybrid_runs.state``), both in one transaction
(:func:`commit_step`): a run resumes from exactly the steps stored. Statuses::

    created ─start─▶ running ─pause─▶ paused ─resume─▶ running ─▶ done
                      │  ├─ a site failed the step ─▶ halted ─resume─▶ running
                      │  └─ a step that cannot be taken again ─▶ failed
                      └─ the backend stopped ─▶ interrupted ─resume─▶ running
    created, running, paused, interrupted, halted ─abort─▶ aborted

``halted``: an experimental site refused the step, did not converge, or was lost
(a limit, the control worker restarted, a remote station gone, the operator lost
control); the box holds, the error says which step, which substructure and why,
and once the cause is fixed the run resumes from its last committed step.
``failed`` is final: the integration diverged or a numerical substructure failed
(the same step would fail the same way again), an error of the backend itself, or
a site failure in a run that cannot be rebuilt (:func:`not_rebuildable`).

Ground-motion records are read only from the shipped examples
(:data:`EXAMPLES_DIR`) and the data folder's ``ground-motions/`` (relative paths
of a posted model resolve there): a model document must not make the backend
read whatever file it names.
"""

from __future__ import annotations

import json
import logging
from datetime import datetime
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.db.models import HybridRun, HybridStep, User, utcnow
from backend.db.session import station_of
from backend.hybrid.model_file import HybridModel, ModelFileError, load_model, parse_model
from backend.services import audit, runs
from backend.services.auth import require_role
from backend.services.paging import check_page

log = logging.getLogger(__name__)

#: The shipped examples: ``examples/hybrid/<name>/model.json`` and their records.
EXAMPLES_DIR = Path(__file__).resolve().parents[2] / "examples"
#: Under the data folder: where records for posted models are put.
RECORDS_FOLDER = "ground-motions"
#: Which actions each status allows.
ACTIONS: dict[str, tuple[str, ...]] = {
    "start": ("created",),
    "pause": ("running",),
    "resume": ("paused", "interrupted", "halted"),
    "abort": ("created", "running", "paused", "interrupted", "halted"),
}
ENDED = ("done", "aborted", "failed")
MAX_ERROR_CHARS = 2000


class HybridRunNotFound(LookupError):
    """No hybrid run with that id."""


class HybridRunRefused(RuntimeError):
    """An action the run's status (or another run) does not allow now; nothing changed."""


class InvalidHybridModel(ValueError):
    """A model document that cannot be used; the message says where and why."""


# ---- the model document ------------------------------------------------------------------------
def record_dirs(data_dir: Path) -> list[Path]:
    """The folders ground-motion records may be read from."""
    return [EXAMPLES_DIR.resolve(), (Path(data_dir) / RECORDS_FOLDER).resolve()]


def parse_document(document: dict, data_dir: Path) -> HybridModel:
    """The validated model of a posted ``document``.

    Raises
    ------
    InvalidHybridModel
        A record outside :func:`record_dirs`, a local site with its own ``mixed_mode``,
        or the model is invalid (the reason).
    """
    allowed = record_dirs(data_dir)
    base = allowed[1]
    ground_motion = document.get("ground_motion") if isinstance(document, dict) else None
    components = ground_motion.get("components") if isinstance(ground_motion, dict) else None
    if isinstance(components, list) and any(isinstance(c, dict) and "file" in c for c in components):
        # The model is validated with each record's path as checked here, so the
        # validator's own resolution can never reach a different file.
        components = [_checked_record(component, i, base, allowed) for i, component in enumerate(components)]
        document = {**document, "ground_motion": {**ground_motion, "components": components}}
    try:
        model = parse_model(document, base_dir=base, source="model")
    except ModelFileError as exc:
        raise InvalidHybridModel(str(exc)) from None
    for sub in model.substructures:
        if sub.kind == "experimental" and sub.site.kind == "local" and sub.mixed_mode is not None:
            raise InvalidHybridModel(f"substructure {sub.name!r}: the backend's box uses the worker's mixed-mode "
                                     "settings (change them in the settings), not mixed_mode")
    return model


def _checked_record(component, index: int, base: Path, allowed: list[Path]):
    """``component`` with its ``file`` resolved (``~`` expanded, relative to ``base``,
    links and ``..`` followed) and inside one of ``allowed``.

    Raises
    ------
    InvalidHybridModel
        The resolved path is outside every allowed folder. The message names the
        parameter only: neither the path it resolved to nor whether it exists.
    """
    file = component.get("file") if isinstance(component, dict) else None
    if not isinstance(file, str):
        return component                    # the model's validation says what is wrong
    refused = InvalidHybridModel(f"ground_motion.components[{index}].file: records are read only from the "
                                 f"shipped examples and the data folder's {RECORDS_FOLDER}/ (give the "
                                 "record's name there)")
    try:
        path = (base / Path(file).expanduser()).resolve()
    except (RuntimeError, OSError, ValueError):     # a user without a home, a link loop, a NUL byte
        raise refused from None
    if not any(path.is_relative_to(folder) for folder in allowed):
        raise refused
    return {**component, "file": str(path)}


def model_of(run: HybridRun) -> HybridModel:
    """The stored model of ``run`` (saved validated, with absolute paths)."""
    try:
        return parse_model(run.model, source=f"hybrid run {run.id}")
    except ModelFileError as exc:
        raise HybridRunRefused(f"its model no longer validates: {exc}") from None


def pin_initial_stiffness(session: Session, run: HybridRun, stiffness: dict[str, list[list[float]]]) -> None:
    """Write into ``run``'s saved model the control-point stiffness (6×6) each named
    experimental substructure got from its site at the start, so that a resume builds
    the same K^I."""
    model = json.loads(json.dumps(run.model))
    for substructure in model["substructures"]:
        if substructure["name"] in stiffness:
            substructure["initial_stiffness"] = [[float(v) for v in row] for row in stiffness[substructure["name"]]]
    run.model = model
    session.commit()


def not_rebuildable(model: HybridModel) -> str | None:
    """Why a run of ``model`` cannot be rebuilt from its stored steps, or None.

    A simulated box lived in the process that ran it: a new one would start virgin and
    at rest, not where the run left its specimen. A binary site's displacements are
    relative to the pose when its session opened: a new session would take wherever
    the box is as its zero."""
    simulated = [s.name for s in model.substructures if s.kind == "experimental" and s.site.kind == "simulated"]
    if simulated:
        return f"the simulated box of {', '.join(simulated)} ended with the backend that ran it"
    binary = [s.name for s in model.substructures if s.kind == "experimental" and s.site.kind == "binary"]
    if binary:
        return (f"the binary site of {', '.join(binary)} counts from where its session opened; a new session "
                "would not")
    return None


def require_rebuildable(run: HybridRun, model: HybridModel) -> None:
    """Refuse (:class:`HybridRunRefused`) to rebuild a run :func:`not_rebuildable` says cannot be."""
    reason = not_rebuildable(model)
    if reason is not None:
        raise HybridRunRefused(f"hybrid run {run.id} cannot resume: {reason} (start a new run)")


def examples() -> list[dict]:
    """The shipped examples: ``name`` (the folder), ``description``, ``model`` (paths absolute).
    An example that does not load is left out (and logged)."""
    found = []
    for path in sorted(EXAMPLES_DIR.glob("hybrid/*/model.json")):
        try:
            model = load_model(path)
        except ModelFileError as exc:
            log.warning("hybrid example %s left out: %s", path, exc)
            continue
        found.append({"name": path.parent.name, "description": model.description,
                      "model": model.model_dump(mode="json")})
    return found


# ---- runs --------------------------------------------------------------------------------------
def create_run(session: Session, user: User, model: HybridModel) -> HybridRun:
    """A new run of ``model``, status ``created`` (audited as ``hybrid-create``)."""
    require_role(user, "operator")
    run = HybridRun(name=model.name, model=model.model_dump(mode="json"), status="created",
                    total_steps=model.total_steps(), dt_s=model.integrator.dt_s, dofs=list(model.dofs),
                    created_by=user.id, station=station_of(session))
    session.add(run)
    session.flush()
    audit.add(session, "hybrid-create", f"hybrid run {run.id} ({run.name}) created by {user.username}",
              user=user, run=runs.open_run(session), data={"hybrid_run": run.id})
    session.commit()
    return run


def get_run(session: Session, run_id: int) -> HybridRun:
    """Raises :class:`HybridRunNotFound`."""
    run = session.get(HybridRun, run_id)
    if run is None:
        raise HybridRunNotFound(f"no hybrid run {run_id}")
    return run


def list_runs(session: Session, offset: int = 0, limit: int = 100, station: str | None = None) -> list[HybridRun]:
    """Hybrid runs, newest first: every station's, or ``station``'s."""
    check_page(offset, limit)
    query = select(HybridRun) if station is None else select(HybridRun).where(HybridRun.station == station)
    return list(session.scalars(query.order_by(HybridRun.id.desc()).offset(offset).limit(limit)))


def require_action(session: Session, run: HybridRun, action: str) -> None:
    """Raise :class:`HybridRunRefused` unless ``run`` is this station's and its status allows
    ``action`` (another station's run is driven by that station only)."""
    if run.station != station_of(session):
        raise HybridRunRefused(f"hybrid run {run.id} is station {run.station}'s: only that station can "
                               f"{action} it")
    if run.status not in ACTIONS[action]:
        allowed = " or ".join(ACTIONS[action])
        raise HybridRunRefused(f"hybrid run {run.id} is {run.status}: {action} needs it {allowed}")


def other_active(session: Session, run_id: int) -> HybridRun | None:
    """Another run of this station that is running or paused (it holds the box), or None."""
    return session.scalar(select(HybridRun).where(HybridRun.status.in_(("running", "paused")),
                                                  HybridRun.station == station_of(session),
                                                  HybridRun.id != run_id).limit(1))


def set_status(session: Session, run_id: int, status: str, user: User | None = None,
               error: str | None = None, action: str | None = None) -> HybridRun:
    """Move the run to ``status`` (audited as ``hybrid-<action>``, or ``hybrid-<status>``
    without one); started_at on the first start, ended_at once it ended, ``error`` kept
    (cut to :data:`MAX_ERROR_CHARS`)."""
    run = get_run(session, run_id)
    now = utcnow()
    if status == "running":
        run.started_at = run.started_at or now
        run.run_id = run.run_id or _open_run_id(session)
        run.error = None
    if status in ENDED:
        run.ended_at = now
    if error is not None:
        run.error = error[:MAX_ERROR_CHARS]
    run.status = status
    _audit(session, user, run, action or status, f"{status}" + (f": {error}" if error else ""))
    session.commit()
    return run


def audit_action(session: Session, user: User, run: HybridRun, action: str) -> None:
    """Audit an action the run's thread carries out (pause, abort of a stepping run)."""
    _audit(session, user, run, action, f"{action} asked")
    session.commit()


def _audit(session: Session, user: User | None, run: HybridRun, what: str, message: str) -> None:
    who = f" by {user.username}" if user is not None else ""
    audit.add(session, f"hybrid-{what}", f"hybrid run {run.id} {message}{who}", user=user, run=runs.open_run(session),
              data={"hybrid_run": run.id, "status": run.status, "step": run.step, "error": run.error})


def _open_run_id(session: Session) -> int | None:
    run = runs.open_run(session)
    return None if run is None else run.id


def interrupt_running(session: Session) -> int:
    """This station's runs left ``running`` by a backend that stopped become ``interrupted``
    (call on start)."""
    found = list(session.scalars(select(HybridRun.id).where(HybridRun.status == "running",
                                                            HybridRun.station == station_of(session))))
    for run_id in found:
        set_status(session, run_id, "interrupted", error="the backend stopped during the run")
    return len(found)


# ---- steps -------------------------------------------------------------------------------------
def commit_step(session: Session, run_id: int, record: dict, state: dict) -> None:
    """Store one committed step and the coordinator's state after it, in one transaction."""
    run = get_run(session, run_id)
    session.add(HybridStep(hybrid_run_id=run_id, index=int(record["index"]), record=record))
    run.step, run.state = int(state["index"]), state
    session.commit()


def list_steps(session: Session, run_id: int, after: int | None = None, limit: int = 100) -> list[dict]:
    """Step records with an index above ``after`` (all when None), in index order."""
    check_page(0, limit)
    query = select(HybridStep.record).where(HybridStep.hybrid_run_id == run_id)
    if after is not None:
        query = query.where(HybridStep.index > after)
    return list(session.scalars(query.order_by(HybridStep.index).limit(limit)))


def history(session: Session, run_id: int) -> list[dict]:
    """Every committed step record of the run, in index order."""
    return list(session.scalars(select(HybridStep.record).where(HybridStep.hybrid_run_id == run_id)
                                .order_by(HybridStep.index)))


def public(run: HybridRun, progress: tuple[float | None, float | None] = (None, None)) -> dict:
    """The run as the API shows it; ``progress`` = (steps_per_s, eta_s) while it runs."""
    def iso(value: datetime | None) -> str | None:
        return None if value is None else value.isoformat()

    steps_per_s, eta_s = progress
    return {"id": run.id, "name": run.name, "station": run.station, "status": run.status, "step": run.step,
            "total_steps": run.total_steps, "dt_s": run.dt_s, "dofs": list(run.dofs), "run_id": run.run_id,
            "created_at": iso(run.created_at), "started_at": iso(run.started_at), "ended_at": iso(run.ended_at),
            "eta_s": eta_s, "steps_per_s": steps_per_s, "error": run.error}
