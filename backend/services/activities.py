"""A run's function-generator tests and playlists: their parameters, start, end and window.

An activity starts when the worker accepts a ``function`` or ``playlist`` command
(:func:`start`, in the open run) and ends when the worker says its plan ended
(:func:`end_running`): ``completed`` (the plan's ``plan-done``), ``cancelled``
(a hold: the operator's cancel, the watchdog) or ``faulted`` (any other hold: a
limit trip, an e-stop; :class:`backend.runtime.step_store.StepStore`). One plan
runs at a time, so at most one activity is running; one left running when another
starts, or when the backend starts, is closed as ``interrupted``. Its window
``[t_start, t_end]`` is the controller's clock on the run's time axis (the run's
``time_offset_s`` added, as to the steps' ``time_s`` and the sample archive's
times), so the steps stored in it are its rows (``Step.activity_id``) and the
continuous data of the window is :func:`backend.services.samples.query` over it.
"""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.db.models import ACTIVITY_KINDS, Activity, Run, Step, User, utcnow
from backend.db.session import station_of
from backend.services import audit
from backend.services.runs import get_run


def running(session: Session) -> Activity | None:
    """This station's activity without an outcome yet, or None."""
    return session.scalar(select(Activity).join(Run, Activity.run_id == Run.id)
                          .where(Activity.outcome.is_(None), Run.station == station_of(session))
                          .order_by(Activity.id.desc()).limit(1))


def start(session: Session, run: Run, user: User | None, kind: str, params: dict, summary: str,
          t_start: float) -> Activity:
    """Record that ``kind`` started at ``t_start`` (controller clock, s) in ``run``, and commit.
    ``t_start`` and the end's ``t_end`` are the controller's; the run's time offset is added.

    Raises ValueError for a kind not in :data:`ACTIVITY_KINDS`."""
    if kind not in ACTIVITY_KINDS:
        raise ValueError(f"activity kind {kind!r}: use one of {', '.join(ACTIVITY_KINDS)}")
    stale = running(session)
    if stale is not None:
        _end(session, stale, "interrupted", f"a {kind} started before its end was known", stale.t_start)
    activity = Activity(run_id=run.id, kind=kind, params=audit.bounded_data(params), summary=summary,
                        user_id=None if user is None else user.id, t_start=float(t_start) + run.time_offset_s)
    session.add(activity)
    session.commit()
    return activity


def _end(session: Session, activity: Activity, outcome: str, reason: str, t_end: float | None) -> None:
    run = session.get(Run, activity.run_id)
    end = activity.t_start if t_end is None else max(activity.t_start, float(t_end) + run.time_offset_s)
    activity.ended_at, activity.t_end, activity.outcome, activity.reason = utcnow(), end, outcome, reason or None
    message = f"{activity.kind} {activity.id} {outcome}" + (f": {reason}" if reason else "")
    audit.add(session, "activity-end", message, run=run,
              data={"activity_id": activity.id, "kind": activity.kind, "outcome": outcome, "reason": reason,
                    "t_start": activity.t_start, "t_end": end})


def end_running(session: Session, outcome: str, reason: str = "", t_end: float | None = None,
                kind: str | None = None) -> Activity | None:
    """End the running activity (of ``kind``, if given) with ``outcome`` at ``t_end``
    (controller clock, s; its start if unknown), audited as ``activity-end``, and commit;
    the activity, or None when none was running."""
    activity = running(session)
    if activity is None or (kind is not None and activity.kind != kind):
        return None
    _end(session, activity, outcome, reason, t_end)
    session.commit()
    return activity


def interrupt_running(session: Session, reason: str = "the backend stopped while it ran") -> int:
    """Close a running activity as ``interrupted`` (on start: its plan's end was never heard)."""
    return int(end_running(session, "interrupted", reason) is not None)


def list_activities(session: Session, run_id: int) -> list[tuple[Activity, int]]:
    """A run's activities, oldest first, each with how many steps it holds. Raises RunNotFound."""
    get_run(session, run_id)
    counts = (select(Step.activity_id, func.count().label("n")).where(Step.run_id == run_id)
              .group_by(Step.activity_id).subquery())
    rows = session.execute(select(Activity, func.coalesce(counts.c.n, 0))
                           .outerjoin(counts, counts.c.activity_id == Activity.id)
                           .where(Activity.run_id == run_id).order_by(Activity.id))
    return [(activity, int(n)) for activity, n in rows]
