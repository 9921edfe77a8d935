"""The bridge's ``store`` callback: each journaled step into the open run; and the
functions and playlists of the run (their start from the command, their end from
the worker's ``plan-done`` and ``abort`` events: :mod:`backend.services.activities`).

A step that arrives while no run is open goes into an implicit run
(:data:`backend.services.runs.IMPLICIT_RUN_NAME`), opened for it in the name
of the holder of control, or else of an admin, with the configuration in use;
the next explicit run closes it. A function or playlist started while no run is
open opens one likewise, so that its record and its continuous data are kept.

Entries are committed by the step path's one writer (:mod:`backend.runtime.commit_writer`),
lingering (while a remote session holds control) for the next remote step's audit row to
share their commit; an entry is stored (committed) when the call returns, so the bridge
acknowledges only what is stored.

A station has one store per box (``box_id``): each box's worker journals its own
steps, stored as that box's (:func:`backend.services.steps.store_journal_entry`),
a station step's records with the station step's number they carry.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

from sqlalchemy.orm import Session

from backend.db.models import User, check_box
from backend.runtime.bridge import WORKER_RESTARTED
from backend.runtime.commit_writer import CommitWriter
from backend.services import activities, audit, control, runs, steps, users

log = logging.getLogger(__name__)

# The worker's plan names that are activities.
ACTIVITY_PLANS = frozenset({"function", "playlist"})
# The worker's reasons of a hold that cancels (its cancel command, "cancelled by <who>[: why]",
# and its watchdog): any other hold is a trip (a limit, a step that failed) and faults the
# activity, latched or not.
CANCEL_REASONS = ("cancelled by ", "no backend heartbeat")


class StepStore:
    """Parameters
    ----------
    writer : CommitWriter
        Commits the entries (with the remote steps' audit rows).
    current_config : callable() -> dict
        The worker configuration in use (JSON), the snapshot of an implicit run.
    linger_s : callable() -> float
        How long the next entry may wait for another job to share its commit, s
        (``RemoteControl.journal_linger_s``).
    clock : callable() -> float
        The controller's time now (s: the worker's status), the end of an activity; asked
        once its end is heard, so at or after the tick its last step was recorded on.
    box_id : str
        The station's box whose worker's journal this stores ("A" for a one-box setup).
    """

    def __init__(self, writer: CommitWriter, current_config: Callable[[], dict], linger_s: Callable[[], float],
                 clock: Callable[[], float] | None = None, *, box_id: str = "A"):
        self.box_id = check_box(box_id)
        self.writer = writer
        self.current_config = current_config
        self.linger_s = linger_s
        self.clock = clock
        # The end of a plan heard while no activity was running: a plan that ended before its
        # start was recorded (its command's answer and its end race). Read and written by jobs
        # on the writer's thread only.
        self._early_end: tuple[str | None, str, str, float] | None = None

    def __call__(self, entry: dict) -> None:
        """Store one journal entry ``{"seq", "record", ...}`` and return once it is committed;
        raising leaves it unacknowledged."""
        self.writer.submit(lambda session: self._store(session, entry), linger_s=self.linger_s()).result()

    def _store(self, session: Session, entry: dict) -> None:
        run = runs.open_run(session) or self._implicit_run(session)
        try:
            steps.store_journal_entry(session, run.id, entry, box=self.box_id)
        except steps.InvalidJournalEntry as exc:
            # Stored nowhere else: kept in the audit log, and acknowledged so it
            # does not come back forever.
            session.rollback()
            audit.record(session, "journal-rejected", f"box {self.box_id}'s journal entry {entry.get('seq')}: {exc}",
                         run=run, data={"box": self.box_id, "entry": entry})

    def start_activity(self, user, kind: str, params: dict, summary: str, t_start: float) -> None:
        """Record a function or playlist the worker started at ``t_start`` (controller
        clock, s) in the open run (an implicit one if none is), once committed."""
        def record(session: Session) -> None:
            run = runs.open_run(session) or self._implicit_run(session)
            activities.start(session, run, session.get(User, user.id), kind, params, summary, t_start)
            early, self._early_end = self._early_end, None
            if early is not None and early[0] in (None, kind) and early[3] >= t_start:
                activities.end_running(session, early[1], early[2], early[3], kind)
        self.writer.submit(record).result()

    def plan_event(self, event: str, data: dict) -> None:
        """A worker event (the bridge's ``notify``): ``plan-done`` completes the running
        function or playlist; ``abort`` (a hold) cancels it when it was the operator's
        cancel or the watchdog's hold (:data:`CANCEL_REASONS`) and no fault is latched,
        else faults it (an e-stop, a limit trip); a new worker (``worker-restarted``)
        interrupts it: its plan ended with the worker that ran it."""
        if event == WORKER_RESTARTED:          # its plan ended with it, where nobody heard
            self.writer.submit(lambda session: activities.interrupt_running(
                session, f"the control worker restarted (pid {data.get('previous_pid')} → {data.get('pid')}) "
                         "while it ran")).result()
            return
        if event == "plan-done" and data.get("plan") in ACTIVITY_PLANS:
            outcome, reason, kind = "completed", "", data["plan"]
        elif event == "abort":
            reason, kind = str(data.get("reason") or ""), None
            outcome = "cancelled" if not data.get("fault") and reason.startswith(CANCEL_REASONS) else "faulted"
        else:
            return
        t_end = None
        if self.clock is not None:
            try:
                t_end = float(self.clock())
            except (RuntimeError, TimeoutError, OSError, KeyError, TypeError, ValueError) as exc:
                log.warning("the worker's time at the end of a %s is unknown (%s): its window ends "
                            "where it started", kind or "plan", exc)

        def end(session: Session) -> None:
            if activities.end_running(session, outcome, reason, t_end, kind) is None and t_end is not None:
                self._early_end = (kind, outcome, reason, t_end)
        self.writer.submit(end).result()

    def _implicit_run(self, session: Session):
        operator = control.holder(session) or next(
            u for u in users.list_users(session) if u.role == "admin")
        return runs.start_run(session, operator, self.current_config(),
                              "steps that arrived while no run was open", specimen_name=runs.IMPLICIT_RUN_NAME)
