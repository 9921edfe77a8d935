"""A remote step's audit row (``remote_control.run_step``): written ahead by the step path's
one writer, committed while the worker takes the command, and always committed before the
step is answered; a refused step gets a second row saying why. A real database; a stand-in
worker."""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import event, select

from backend.db.models import Event
from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.runtime.commit_writer import CommitWriter
from backend.services import remote_control
from backend.services.remote_control import RemoteControl, RemoteRefused
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig
from control_worker.worker.shared_state import PHASES

HOLDER = ("127.0.0.1:5000", "coordinator")
TARGET = [5e-4, 0.0, 0.0, 0.0, 0.0, 0.0]
MODES = ["displacement"] * 6


class _CommitGate:
    """Every commit on ``engine`` says it started and waits for ``release``."""

    def __init__(self, engine):
        self.committing, self.release = threading.Event(), threading.Event()
        self.release.set()
        event.listen(engine, "commit", self._commit)

    def _commit(self, connection) -> None:
        self.committing.set()
        assert self.release.wait(10)


class _Worker:
    """The bridge: ``step`` is accepted (or refused) and ends at once; it notes whether the
    step's audit commit had started by the time the command reached it."""

    def __init__(self, gate: _CommitGate, refusal: str | None = None):
        self.gate, self.refusal = gate, refusal
        self.audit_before_answer: bool | None = None

    def call(self, method: str, params: dict, while_waiting=None) -> dict:
        assert method == "step" and params["target"] == TARGET
        # the row is handed over once the command is out, not before (its ORM work would delay it)
        self.handed_before_sent = self.gate.committing.wait(0.2)
        while_waiting()
        self.audit_before_answer = self.gate.committing.wait(5)
        if self.refusal:
            raise WorkerError("refused", self.refusal)
        return {"time": 1.0, "interruptions": 0}


#: The held signals of a worker that recorded no step since the start (the tick values answer).
NO_HELD_RECORD = {"held_displacement": np.zeros(6), "held_load": np.zeros(6), "held_time": 0.0, "held_averaged": 0}


class _Reader:
    def snapshot(self, names=None) -> dict:
        return {"time": 2.0, "phase": PHASES.index("idle"), "interruptions": 0, "cartesian_target": np.zeros(6),
                "measured_displacement": np.array(TARGET), "measured_load": np.zeros(6),
                "stiffness": np.zeros(36), **NO_HELD_RECORD}


@pytest.fixture()
def state(tmp_path):
    url = f"sqlite:///{tmp_path / 'audit.sqlite3'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    make_session = make_sessionmaker(engine)
    gate = _CommitGate(engine)
    remote = RemoteControl(enabled=True, token="t0ken")
    remote.holder = HOLDER
    writer = CommitWriter(make_session)
    yield SimpleNamespace(remote_control=remote, sessionmaker=make_session, commit_writer=writer, gate=gate,
                          worker_config=WorkerConfig(), telemetry=SimpleNamespace(reader=_Reader),
                          bridge=_Worker(gate))
    writer.stop()
    engine.dispose()


def _rows(state) -> list[Event]:
    with state.sessionmaker() as session:
        return list(session.scalars(select(Event).where(Event.kind == "command").order_by(Event.id)))


def test_a_steps_row_is_committed_while_the_worker_takes_it_and_before_the_answer(state):
    state.gate.release.clear()
    answered: list = []
    stepping = threading.Thread(target=lambda: answered.append(remote_control.run_step(state, TARGET, MODES)))
    stepping.start()
    assert state.gate.committing.wait(10)
    stepping.join(0.5)
    assert not answered and _rows(state) == []         # the step ended, but its row is not committed yet
    state.gate.release.set()
    stepping.join(10)
    assert answered and answered[0]["converged"]
    assert state.bridge.audit_before_answer            # the commit overlapped the worker's round trip
    assert not state.bridge.handed_before_sent         # and began only once the command was out
    [row] = _rows(state)
    assert row.message == f"gateway {HOLDER[0]} session {HOLDER[1]}: step"
    assert row.data["params"]["target"] == TARGET and row.data["session"] == HOLDER[1]


def test_a_step_the_worker_refuses_has_a_second_row_saying_why(state):
    state.bridge.refusal = "the e-stop is pressed"
    with pytest.raises(RemoteRefused, match="the e-stop is pressed"):
        remote_control.run_step(state, TARGET, MODES)
    state.commit_writer.submit(lambda session: None).result()      # the writer is done
    first, second = _rows(state)
    assert first.message.endswith(": step")
    assert "step refused" in second.message and "e-stop" in second.data["refused"]
    assert second.data["client"] == HOLDER[0]


def test_a_target_outside_the_limits_is_refused_with_nothing_sent_or_written(state):
    with pytest.raises(RemoteRefused, match="outside the limits"):
        remote_control.run_step(state, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], MODES)
    assert state.bridge.audit_before_answer is None and _rows(state) == []


def test_a_new_configurations_limits_are_in_force_at_the_next_step(state):
    """The limits are computed once per configuration: a configuration saved meanwhile (a new,
    frozen object) is what the next remote step is checked against."""
    remote_control.check_remote(state, TARGET, MODES)
    limits = state.worker_config.limit_settings()
    tight = limits.model_copy(update={"displacement": limits.displacement.model_copy(
        update={"lower": (-1e-4,) * 6, "upper": (1e-4,) * 6})})
    state.worker_config = state.worker_config.model_copy(update={"limits": tight})
    with pytest.raises(RemoteRefused, match="outside the limits: x=0.0005"):
        remote_control.check_remote(state, TARGET, MODES)
    state.worker_config = WorkerConfig()
    remote_control.check_remote(state, TARGET, MODES)
