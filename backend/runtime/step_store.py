"""The bridge's ``store`` callback: each journaled step into the open run.

A step that arrives while no run is open goes into an implicit run
(:data:`backend.services.runs.IMPLICIT_RUN_NAME`), opened for it in the name
of the holder of control, or else of an admin, with the configuration in use;
the next explicit run closes it.

Entries are committed by the step path's one writer (:mod:`backend.runtime.commit_writer`),
lingering (while a remote session holds control) for the next remote step's audit row to
share their commit; an entry is stored (committed) when the call returns, so the bridge
acknowledges only what is stored.
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy.orm import Session

from backend.runtime.commit_writer import CommitWriter
from backend.services import audit, control, runs, steps, users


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
    """

    def __init__(self, writer: CommitWriter, current_config: Callable[[], dict], linger_s: Callable[[], float]):
        self.writer = writer
        self.current_config = current_config
        self.linger_s = linger_s

    def __call__(self, entry: dict) -> None:
        """Store one journal entry ``{"seq", "record", ...}`` and return once it is committed;
        raising leaves it unacknowledged."""
        self.writer.submit(lambda session: self._store(session, entry), linger_s=self.linger_s()).result()

    def _store(self, session: Session, entry: dict) -> None:
        run = runs.open_run(session) or self._implicit_run(session)
        try:
            steps.store_journal_entry(session, run.id, entry)
        except steps.InvalidJournalEntry as exc:
            # Stored nowhere else: kept in the audit log, and acknowledged so it
            # does not come back forever.
            session.rollback()
            audit.record(session, "journal-rejected", f"journal entry {entry.get('seq')}: {exc}",
                         run=run, data={"entry": entry})

    def _implicit_run(self, session: Session):
        operator = control.holder(session) or next(
            u for u in users.list_users(session) if u.role == "admin")
        return runs.start_run(session, operator, self.current_config(),
                              "steps that arrived while no run was open", specimen_name=runs.IMPLICIT_RUN_NAME)
