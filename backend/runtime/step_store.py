"""The bridge's ``store`` callback: each journaled step into the open run.

A step that arrives while no run is open goes into an implicit run
(:data:`backend.services.runs.IMPLICIT_RUN_NAME`), opened for it in the name
of the holder of control, or else of an admin, with the configuration in use;
the next explicit run closes it.
"""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy.orm import Session, sessionmaker

from backend.services import audit, control, runs, steps, users


class StepStore:
    """Parameters
    ----------
    make_session : sessionmaker
        Gives a database session per stored step.
    current_config : callable() -> dict
        The worker configuration in use (JSON), the snapshot of an implicit run.
    """

    def __init__(self, make_session: sessionmaker, current_config: Callable[[], dict]):
        self.make_session = make_session
        self.current_config = current_config

    def __call__(self, entry: dict) -> None:
        """Store one journal entry ``{"seq", "record", ...}``; raising leaves it unacknowledged."""
        with self.make_session() as session:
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
