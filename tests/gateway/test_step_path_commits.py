"""The step path's one writer (``backend.runtime.commit_writer``): a journal entry and the
next remote step's audit row in one commit; nothing answered before its commit; one bad
job fails only itself. A real database file; the commits counted on the engine."""

from __future__ import annotations

import sqlite3
import threading
from types import SimpleNamespace

import pytest
from sqlalchemy import event, func, select

from backend.db.models import Event, Step
from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.runtime.commit_writer import JOURNAL_LINGER_S, CommitWriter
from backend.runtime.step_store import StepStore
from backend.services import audit, users
from backend.services.remote_control import RemoteControl, audit_remote
from tests.backend.storage_fixtures import journal_entry

HOLDER = ("127.0.0.1:5000", "coordinator")


class _NotedWriter(CommitWriter):
    """Says when a job was submitted (a journal entry stored on another thread)."""

    def __init__(self, make_session):
        super().__init__(make_session)
        self.submitted = threading.Event()

    def submit(self, work, linger_s: float = 0.0):
        future = super().submit(work, linger_s)
        self.submitted.set()
        return future


@pytest.fixture()
def database(tmp_path):
    url = f"sqlite:///{tmp_path / 'commits.sqlite3'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    make_session = make_sessionmaker(engine)
    with make_session() as session:
        users.ensure_first_admin(session, "admin-password-for-tests")
    commits: list[int] = []
    gate, run_opened = threading.Event(), threading.Event()
    gate.set()

    def counted(connection) -> None:
        assert gate.wait(10)
        commits.append(1)
    def executed(connection, cursor, statement, *args) -> None:
        if statement.startswith("INSERT INTO runs"):
            run_opened.set()
    event.listen(engine, "commit", counted)
    event.listen(engine, "before_cursor_execute", executed)
    writer = _NotedWriter(make_session)
    yield SimpleNamespace(make_session=make_session, writer=writer, commits=commits, gate=gate,
                          run_opened=run_opened, path=tmp_path / "commits.sqlite3")
    writer.stop()
    engine.dispose()


def _count(database, model) -> int:
    with database.make_session() as session:
        return session.scalar(select(func.count()).select_from(model))


def _messages(database) -> list[str]:
    """What each event since the fixture's says, oldest first, without its gateway prefix."""
    with database.make_session() as session:
        return [row.message.rsplit(": ", 1)[-1] if row.kind == "command" else row.kind
                for row in session.scalars(select(Event).where(Event.kind != "user-create").order_by(Event.id))]


def _audit_row(database, what: str):
    state = SimpleNamespace(remote_control=RemoteControl(enabled=True, token="t"))
    return lambda session: audit_remote(state, session, "command", what, {}, holder=HOLDER)


def _storing(database, entry: dict) -> threading.Thread:
    """A journal entry stored as the bridge does, in a thread, waiting for the next audit row
    as long as a test may need; returns once it is handed to the writer."""
    database.writer.submitted.clear()
    stored = threading.Thread(target=StepStore(database.writer, lambda: {}, lambda: 30.0), args=(entry,))
    stored.start()
    assert database.writer.submitted.wait(10)
    return stored


def test_a_journal_entry_and_the_next_steps_audit_row_share_one_commit(database):
    stored = _storing(database, journal_entry(1))
    stored.join(0.2)
    assert stored.is_alive() and database.commits == []     # it waits for a row to share its commit
    database.writer.submit(_audit_row(database, "step")).result(10)
    stored.join(10)
    assert not stored.is_alive()
    assert _count(database, Step) == 1 and _messages(database) == ["run-start", "step"]
    assert len(database.commits) == 1       # the implicit run, the entry and the row: one commit


def test_a_lingering_entry_holds_no_lock_and_runs_nothing_until_its_group_is_committed(database):
    """While an entry waits for the next audit row, another writer (the sample archive, the
    API) writes at once: no transaction of the writer's is open; the entry's rows are made
    when the group is committed."""
    stored = _storing(database, journal_entry(1))
    stored.join(0.2)
    assert stored.is_alive() and not database.run_opened.is_set()      # nothing ran yet
    other = sqlite3.connect(database.path, timeout=0)                 # no busy wait: locked is an error
    try:
        other.execute("BEGIN IMMEDIATE")
        other.execute("INSERT INTO events (time, kind, message, data) VALUES "
                      "('2026-12-16 00:00:00', 'note', 'written meanwhile', '{}')")
        other.commit()
    finally:
        other.close()
    database.writer.submit(_audit_row(database, "step")).result(10)
    stored.join(10)
    assert _count(database, Step) == 1 and _messages(database) == ["note", "run-start", "step"]


def test_a_lingering_entry_alone_is_committed_once_its_wait_is_over(database):
    future = database.writer.submit(_audit_row(database, "alone"), linger_s=0.01)
    future.result(10)
    assert len(database.commits) == 1 and _messages(database) == ["alone"]


def test_nothing_is_answered_before_its_commit(database):
    database.gate.clear()
    future = database.writer.submit(_audit_row(database, "step"))
    with pytest.raises(TimeoutError):
        future.result(0.3)
    database.gate.set()
    future.result(10)
    assert _messages(database) == ["step"]


def test_a_failing_job_fails_only_itself(database):
    database.gate.clear()                           # the three jobs end up in one group
    first = database.writer.submit(_audit_row(database, "before"), linger_s=30.0)

    def broken(session):
        audit.add(session, "command", "never stored")
        raise ValueError("a broken job")
    bad = database.writer.submit(broken, linger_s=30.0)
    last = database.writer.submit(_audit_row(database, "after"))
    database.gate.set()
    assert first.result(10) is None and last.result(10) is None
    with pytest.raises(ValueError, match="a broken job"):
        bad.result(10)
    assert _messages(database) == ["before", "after"]


def test_an_invalid_journal_entry_in_a_group_is_rejected_alone_and_the_audit_row_kept(database):
    stored = _storing(database, {"seq": 1, "record": {"not": "a record"}})
    database.writer.submit(_audit_row(database, "step")).result(10)
    stored.join(10)
    assert not stored.is_alive() and _count(database, Step) == 0
    assert sorted(_messages(database)) == ["journal-rejected", "run-start", "step"]


def test_journal_entries_linger_only_while_a_remote_session_holds_control():
    remote = RemoteControl(enabled=True, token="t")
    assert remote.journal_linger_s() == 0.0         # no audit row is coming: committed at once
    remote.holder = HOLDER
    assert remote.journal_linger_s() == JOURNAL_LINGER_S > 0


def test_bad_input_is_refused_and_nothing_is_queued(database):
    with pytest.raises(ValueError, match="linger_s"):
        database.writer.submit(lambda session: None, linger_s=-1.0)
    assert database.commits == []


def test_a_job_handed_over_after_the_writer_stopped_is_committed_on_the_spot(database):
    """Never refused (a remote step's audit row is handed over once its command is out)."""
    database.writer.stop()
    future = database.writer.submit(_audit_row(database, "late"))
    assert future.done() and future.result() is None
    assert _messages(database) == ["late"] and len(database.commits) == 1
