"""One thread commits the step path's rows: a remote step's audit row and the journal
entry of the step before it, in one transaction, one commit (one fsync) a step.

Two writers in one process (the bridge storing a journal entry, the gateway's step
auditing itself) each paid an fsync'd commit a step, and the second waited for the
first through SQLite's busy handler (sleeps of 1, 2, 5 ms). Here a job is a function
of a database session that adds rows (and may commit: in a group its commit only
flushes); jobs are run in the order submitted, and every job due is committed
together. A job may *linger* (a journal entry: nobody is waiting for its answer but
the worker's acknowledgement) up to ``linger_s`` for a job that must not wait (a
remote step's audit row), so that they share a commit.

A group's jobs run together when it is committed, not as they come: a lingering
journal entry holds no transaction (nor SQLite's write lock: the sample archive and
the API write meanwhile) and takes no interpreter time while it waits, and its work
(the ORM's, which holds the GIL) runs after the remote step's audit row was handed
over, while the box moves, rather than on the path of that step's command or of the
answer of the step before.

A job's future is set only once its rows are committed. If anything in a group fails
(a job raises or rolls back, the commit fails), nothing of it is committed: the group
is rolled back and each of its jobs run again alone, in its own session, so one bad
job fails only itself.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future

from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger(__name__)

#: Longest a journal entry waits for a remote step's audit row to share its commit, s
#: (the next remote step's execute comes a few ms after the step before ended).
JOURNAL_LINGER_S = 0.02


class _RolledBack(Exception):
    """A job rolled the group's session back: the group is run again job by job."""


class _GroupSession(Session):
    """The session a group of jobs shares: a job's ``commit`` only flushes (the writer
    commits the group once), a job's ``rollback`` fails the group."""

    def commit(self) -> None:
        self.flush()

    def rollback(self) -> None:
        raise _RolledBack("a job rolled back its session")

    def commit_group(self) -> None:
        Session.commit(self)

    def rollback_group(self) -> None:
        Session.rollback(self)


class _Job:
    def __init__(self, work: Callable[[Session], object], due: float):
        self.work, self.due, self.future = work, due, Future()


class CommitWriter:
    """The one writer of the step path's rows.

    Parameters
    ----------
    make_session : sessionmaker
        The application's session factory (its engine and options are used for the
        groups' sessions too).
    """

    def __init__(self, make_session: sessionmaker):
        self.make_session = make_session
        self._make_group_session = sessionmaker(class_=_GroupSession, **make_session.kw)
        self._queue: list[_Job] = []
        self._changed = threading.Condition()
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="commit-writer", daemon=True)
        self._thread.start()

    def submit(self, work: Callable[[Session], object], linger_s: float = 0.0) -> Future:
        """Have ``work(session)`` run and committed, within ``linger_s`` s (0: at once, with
        every job waiting); its future gets ``work``'s result once committed, or its error.
        Once the writer is stopped the job is committed alone, on the calling thread, before
        this returns: a job handed over is never refused (a remote step's audit row is handed
        over once its command is out).
        """
        if linger_s < 0:
            raise ValueError(f"linger_s must be >= 0, got {linger_s}")
        job = _Job(work, time.monotonic() + linger_s)
        with self._changed:
            stopped = self._stopping
            if not stopped:
                self._queue.append(job)
                self._changed.notify()
        if stopped:
            self._commit_alone(job)
        return job.future

    def stop(self, timeout_s: float = 10.0) -> None:
        """Commit what is queued (lingering or not), then end the thread."""
        with self._changed:
            self._stopping = True
            self._changed.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while self._commit_group():
            pass

    def _commit_group(self) -> bool:
        """Take jobs as they come until the earliest is due (at once when stopping), then run
        them in one transaction and commit it; False when stopped with nothing queued."""
        taken: list[_Job] = []
        while True:
            jobs = self._take(None if not taken else min(job.due for job in taken) - time.monotonic())
            if not jobs and not taken:
                if self._stopping:
                    return False
                continue
            taken += jobs
            if self._stopping or min(job.due for job in taken) <= time.monotonic():
                break
        with self._make_group_session() as session:
            try:
                results = [job.work(session) for job in taken]
                session.commit_group()
            except Exception:  # noqa: BLE001 - each job again alone: it fails only itself
                session.rollback_group()
                log.debug("a group of %d commits failed; committing them one by one", len(taken), exc_info=True)
                for job in taken:
                    self._commit_alone(job)
                return True
        for job, result in zip(taken, results):
            job.future.set_result(result)
        return True

    def _take(self, wait_s: float | None) -> list[_Job]:
        """The queued jobs, once there are any (waiting at most ``wait_s`` s; None: until
        one comes or the writer stops)."""
        with self._changed:
            if not self._queue and not self._stopping and (wait_s is None or wait_s > 0):
                self._changed.wait(wait_s)
            jobs, self._queue = self._queue, []
            return jobs

    def _commit_alone(self, job: _Job) -> None:
        try:
            with self.make_session() as session:
                result = job.work(session)
                session.commit()
        except Exception as exc:  # noqa: BLE001 - the submitter gets it
            job.future.set_exception(exc)
        else:
            job.future.set_result(result)
