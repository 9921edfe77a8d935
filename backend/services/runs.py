"""Test runs: start, stop, and the runs a restart left open (DESIGN §6).

At most one run of a station is open (``stopped_at`` NULL) at a time; a run
belongs to the station that started it (:func:`backend.db.session.station_of`),
and only that station stops, interrupts or reopens it. A run keeps a
snapshot of the configuration it ran with, so editing the configuration later
does not change the record. Exit statuses: ``success``, ``aborted`` (stopped by
the operator), ``failed`` (a limit trip, a fault) and ``interrupted`` (the
backend stopped while the run was open: :func:`interrupt_open_runs` on start).
An interrupted run can be reopened (:func:`reopen_run`) while no other run is
open, so that a test goes on in the run it started in after a restart.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db.models import EXIT_STATUSES, Activity, Run, SampleChunk, Step, User, utcnow
from backend.db.session import station_of
from backend.services import audit
from backend.services.auth import require_role
from backend.services.paging import check_page

MAX_SPECIMEN_NAME_LENGTH = 200
# The run that catches steps arriving while no run is open (see backend.runtime.step_store).
IMPLICIT_RUN_NAME = "(steps outside a run)"
# A reopened run's time axis goes on this long after the last time it stored, s, plus the
# new worker's clock (which started at 0 with it): one axis, the restart a visible gap.
REOPEN_GAP_S = 1.0


class RunAlreadyOpen(RuntimeError):
    """A run is open; stop it first."""


class NoOpenRun(RuntimeError):
    """No run is open."""


class RunNotReopenable(RuntimeError):
    """Only a run closed as ``interrupted`` is reopened."""


class RunNotFound(LookupError):
    """No run with that id."""


class InvalidRun(ValueError):
    """A snapshot that is not a JSON object, a name too long, an unknown exit status."""


def open_run(session: Session) -> Run | None:
    """This station's open run, or None."""
    return session.scalar(select(Run).where(Run.stopped_at.is_(None), Run.station == station_of(session))
                          .order_by(Run.id.desc()).limit(1))


def get_run(session: Session, run_id: int) -> Run:
    """The run with ``run_id``; raises :class:`RunNotFound`."""
    run = session.get(Run, run_id)
    if run is None:
        raise RunNotFound(f"no run {run_id}")
    return run


def list_runs(session: Session, offset: int = 0, limit: int = 100, station: str | None = None) -> list[Run]:
    """Runs, newest first: every station's, or ``station``'s."""
    check_page(offset, limit)
    query = select(Run) if station is None else select(Run).where(Run.station == station)
    return list(session.scalars(query.order_by(Run.id.desc()).offset(offset).limit(limit)))


ALL_STATIONS = "all"


def chosen_station(session: Session, station: str | None) -> str | None:
    """What a list's ``station`` filter means: None (absent) is this station, ``"all"`` every
    station (None to :func:`list_runs`), else that station."""
    if station is None:
        return station_of(session)
    return None if station == ALL_STATIONS else station


def stations(session: Session) -> list[str]:
    """The stations with runs in the database, by name."""
    return list(session.scalars(select(Run.station).distinct().order_by(Run.station)))


def start_run(session: Session, operator: User, config_snapshot: dict, specimen_notes: str = "", *,
              configuration_id: int | None = None, specimen_name: str | None = None) -> Run:
    """Open a run (audited as ``run-start``).

    Parameters
    ----------
    operator : User
        Who runs it: an operator or admin.
    config_snapshot : dict
        The full configuration document the run uses.
    specimen_notes : str
    configuration_id : int, optional
        The saved configuration version the snapshot came from.
    specimen_name : str, optional
        A short label (at most 200 characters).

    Raises
    ------
    RunAlreadyOpen
    InsufficientRole
    InvalidRun
        A snapshot that is not a JSON object, or a name too long.
    """
    require_role(operator, "operator")
    if not isinstance(config_snapshot, dict):
        raise InvalidRun("the configuration snapshot is a JSON object")
    if specimen_name is not None and len(specimen_name) > MAX_SPECIMEN_NAME_LENGTH:
        raise InvalidRun(f"a specimen name has at most {MAX_SPECIMEN_NAME_LENGTH} characters")
    current = open_run(session)
    if current is not None:
        raise RunAlreadyOpen(f"run {current.id} is open")
    run = Run(configuration=config_snapshot, configuration_id=configuration_id, operator_id=operator.id,
              specimen_name=specimen_name, specimen_notes=specimen_notes, station=station_of(session))
    session.add(run)
    session.flush()
    audit.add(session, "run-start", f"run {run.id} started by {operator.username}", user=operator, run=run)
    session.commit()
    return run


def close_implicit_run(session: Session) -> None:
    """An explicit run supersedes the implicit run that caught steps outside any run."""
    run = open_run(session)
    if run is not None and run.specimen_name == IMPLICIT_RUN_NAME:
        stop_run(session, "success", "superseded by an explicit run")


def stop_run(session: Session, exit_status: str, reason: str = "", user: User | None = None) -> Run:
    """Close the open run with an exit status (audited as ``run-stop``).

    Raises
    ------
    NoOpenRun
    InvalidRun
        An exit status not in ``success``, ``aborted``, ``failed``, ``interrupted``.
    """
    if exit_status not in EXIT_STATUSES:
        raise InvalidRun(f"exit status {exit_status!r}: use one of {', '.join(EXIT_STATUSES)}")
    run = open_run(session)
    if run is None:
        raise NoOpenRun("no run is open")
    run.stopped_at, run.exit_status, run.reason = utcnow(), exit_status, reason
    audit.add(session, "run-stop", f"run {run.id} stopped: {exit_status}", user=user, run=run,
              data={"exit_status": exit_status, "reason": reason})
    session.commit()
    return run


def interrupt_open_runs(session: Session, reason: str = "the backend stopped while the run was open") -> int:
    """Close this station's open runs as ``interrupted`` (call on start); returns how many.
    Another station's open run is left alone: that station is running it."""
    runs = list(session.scalars(select(Run).where(Run.stopped_at.is_(None), Run.station == station_of(session))))
    now = utcnow()
    for run in runs:
        run.stopped_at, run.exit_status, run.reason = now, "interrupted", reason
        audit.add(session, "run-interrupted", f"run {run.id} marked interrupted", run=run,
                  data={"reason": reason})
    session.commit()
    return len(runs)


def reopen_run(session: Session, run_id: int, user: User) -> Run:
    """Reopen ``run_id``, closed as ``interrupted`` by a restart, while no run is open
    (audited as ``run-reopen``, with when and why it had been closed).

    The implicit run that caught steps since the restart, if open, is closed
    first (as a new run closes it); any other open run refuses. The run's time
    offset becomes the latest time it stored plus :data:`REOPEN_GAP_S`: the new
    worker's clock started at 0, and what it times from now on lands after the
    run's earlier data.

    Raises
    ------
    RunNotFound
    RunNotReopenable
        The run is open, or it ended otherwise than interrupted.
    RunAlreadyOpen
        Another run is open: stop it first.
    InsufficientRole
    """
    require_role(user, "operator")
    run = get_run(session, run_id)
    if run.station != station_of(session):
        raise RunNotReopenable(f"run {run.id} is station {run.station}'s: only that station reopens it")
    if run.stopped_at is None:
        raise RunNotReopenable(f"run {run.id} is open already")
    if run.exit_status != "interrupted":
        raise RunNotReopenable(f"run {run.id} ended {run.exit_status}, not interrupted: only an interrupted "
                               "run is reopened (start a new run instead)")
    current = open_run(session)
    if current is not None and current.specimen_name != IMPLICIT_RUN_NAME:
        raise RunAlreadyOpen(f"run {current.id} is open: stop it before reopening run {run.id}")
    if current is not None:
        stop_run(session, "success", f"superseded by the reopened run {run.id}", user=user)
    closed = {"stopped_at": run.stopped_at.isoformat(), "reason": run.reason}
    run.stopped_at, run.exit_status, run.reason = None, None, None
    run.time_offset_s = latest_time(session, run.id) + REOPEN_GAP_S
    audit.add(session, "run-reopen", f"run {run.id} reopened by {user.username} (it was interrupted)",
              user=user, run=run, data={"interrupted": closed, "time_offset_s": run.time_offset_s})
    session.commit()
    return run


def latest_time(session: Session, run_id: int) -> float:
    """The latest time a run stored (its steps, samples, activities; s on its time axis), 0 if none."""
    times = [session.scalar(select(func.max(Step.time_s)).where(Step.run_id == run_id)),
             session.scalar(select(func.max(SampleChunk.t_end)).where(SampleChunk.run_id == run_id)),
             session.scalar(select(func.max(func.coalesce(Activity.t_end, Activity.t_start)))
                            .where(Activity.run_id == run_id))]
    return max([t for t in times if t is not None], default=0.0)
