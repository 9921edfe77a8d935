"""A remote step's answer is the step's hold (Eq. 5.6, §2.3.3): the hold-averaged pose and
loads its journal record (and so the archive) holds, not one tick's readings; a step ended
early, which has no hold, is answered with the tick it ended at and says so, and a step a
remote hold ended mid-way is in the archive, not converged, with why. The simulated
box in a worker in this process (virtual clock), its shared memory read by the backend's
``remote_control`` behind the real link; a database for the steps' audit rows."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from sqlalchemy import select

from backend.db.models import Step
from backend.db.session import make_engine, make_sessionmaker, upgrade_to_head
from backend.gateway.remote_box import BackendRemoteBox, RemoteRefused
from backend.runtime.commit_writer import CommitWriter
from backend.runtime.gateway_link import GatewayLink
from backend.runtime.step_store import StepStore
from backend.services import users
from backend.services.remote_control import RemoteControl
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.worker.client import WorkerClient
from control_worker.worker.config import WorkerConfig
from control_worker.worker.shared_state import SharedStateReader
from tests.control_worker.worker_harness import virtual_worker

TOKEN = "t0ken"
DISPLACEMENT = ["displacement"] * 6
# The RC pier's stiffness as an operator would enter it (N/m, N·m/rad): mixed mode needs one.
ENTERED = {"initial_stiffness": np.diag([7.5e6, 7.5e6, 2.3e7, 2.3e5, 2.3e5, 4.9e4]).tolist()}
CONFIG = WorkerConfig(heartbeat_timeout_s=0, mixed_mode=ENTERED,
                      ramp_hold=RampHoldSettings(ramp_time_s=0.3, hold_time_s=0.2))
#: Ramps long enough to be caught ramping on a loaded machine (the virtual clock runs flat out).
SLOW = CONFIG.model_copy(update={"ramp_hold": RampHoldSettings(ramp_time_s=20.0, hold_time_s=0.2)})


def _wait_until(predicate, timeout_s: float, message: str):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {message}"
        time.sleep(0.02)
    return value


class _EndReader:
    """The worker's shared memory as the backend reads it; keeps the last snapshot read (a
    remote step's wait reads its end last)."""

    def __init__(self, reader: SharedStateReader):
        self.reader, self.last = reader, None

    def snapshot(self, names=None):
        self.last = self.reader.snapshot(names=names)
        return self.last


class _Bridge:
    """The backend's bridge over a plain worker client."""

    def __init__(self, client: WorkerClient):
        self.client = client

    def call(self, method: str, params: dict | None = None, while_waiting=None, timeout_s: float = 10.0):
        return self.client.request(method, params or {}, timeout_s, while_waiting)


@pytest.fixture()
def remote(tmp_path, request):
    config = getattr(request, "param", CONFIG)
    worker = virtual_worker(tmp_path, config)
    running = threading.Thread(target=worker.run, name="test-worker-loop", daemon=True)
    running.start()
    client = WorkerClient(str(tmp_path / "w.sock"))
    reader = _EndReader(SharedStateReader.attach(worker.shm.name))
    url = f"sqlite:///{tmp_path / 'averages.sqlite3'}"
    upgrade_to_head(url)
    engine = make_engine(url)
    make_session = make_sessionmaker(engine)
    with make_session() as session:
        users.ensure_first_admin(session, "admin-password-for-tests")
    writer = CommitWriter(make_session)
    state = SimpleNamespace(remote_control=RemoteControl(enabled=True, token=TOKEN), sessionmaker=make_session,
                            commit_writer=writer, worker_config=config, bridge=_Bridge(client),
                            telemetry=SimpleNamespace(reader=lambda: reader),
                            hybrid_runs=SimpleNamespace(local_box_run=lambda: None))
    link = GatewayLink(state, TOKEN)
    link.start()
    box = BackendRemoteBox(link.path, TOKEN)
    box.open("127.0.0.1:5000", "averages")
    yield SimpleNamespace(box=box, worker=worker, reader=reader, client=client, writer=writer,
                          make_session=make_session)
    link.stop()
    writer.stop()
    engine.dispose()
    client.close()
    worker.running = False
    running.join(30)
    reader.reader.close()
    worker.close()


def _record(worker, number: int) -> dict:
    """The journal's record ``number`` (1-based), once written: what the archive stores."""
    _wait_until(lambda: worker.journal.last_seq >= number, 30, f"journal record {number}")
    return worker.journal.unacknowledged()[number - 1]["record"]


def _end_tick(reader: _EndReader) -> tuple[list[float], list[float]]:
    return (reader.last["measured_displacement"].reshape(-1)[:6].tolist(),
            reader.last["measured_load"].reshape(-1)[:6].tolist())


def test_a_remote_steps_answer_is_its_archived_hold_average_not_its_last_tick(remote):
    result = remote.box.step([5e-4, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)
    record = _record(remote.worker, 1)
    assert result.converged and result.averaged
    assert result.measured == record["measured"] and result.loads == record["loads"]
    tick_pose, tick_loads = _end_tick(remote.reader)
    assert tick_pose != result.measured and tick_loads != result.loads     # the end tick is one reading


def test_a_mixed_steps_answer_is_its_archived_hold_average(remote):
    modes = ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    result = remote.box.step([2e-4, 0.0, 1500.0, 0.0, 0.0, 0.0], modes)
    record = _record(remote.worker, 1)
    assert record["kind"] == "mixed-step" and result.averaged
    assert result.measured == record["measured"] and result.loads == record["loads"]
    assert _end_tick(remote.reader)[1] != result.loads


@pytest.mark.parametrize("remote", [SLOW], indirect=True)
def test_a_step_ended_early_is_answered_with_where_it_held_as_archived_and_says_it_is_no_average(remote):
    first = remote.box.step([5e-4, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)
    assert first.averaged
    answer: dict = {}

    def step() -> None:
        try:
            answer["result"] = remote.box.step([1.5e-3, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)
        except RemoteRefused as refused:
            answer["refused"] = refused.reason
    stepping = threading.Thread(target=step)
    stepping.start()
    _wait_until(lambda: remote.client.call("status")["phase"] == "ramp", 30, "the second step ramping")
    remote.client.call("cancel")
    stepping.join(60)
    result = answer["result"]
    assert not result.converged and not result.averaged
    record = _record(remote.worker, 2)
    assert record["ended_early"] and (result.measured, result.loads) == (record["measured"], record["loads"])
    assert result.measured != first.measured


@pytest.mark.parametrize("remote", [SLOW], indirect=True)
def test_a_remote_step_held_mid_way_leaves_its_step_in_the_archive(remote):
    """The client went away mid-step (the gateway's hold): the step is archived as not
    converged, where the box held, and why, beside its audit rows."""
    answer: list = []
    stepping = threading.Thread(target=lambda: answer.append(
        remote.box.step([1e-3, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)))
    stepping.start()
    _wait_until(lambda: remote.client.call("status")["measured_pose"][0] > 1e-4, 60, "the step part way")
    remote.box.hold("client gone mid-step")
    stepping.join(60)
    assert answer and not answer[0].converged
    _wait_until(lambda: remote.worker.journal.last_seq >= 1, 30, "the step journaled")
    [entry] = remote.worker.journal.unacknowledged()
    StepStore(remote.writer, lambda: {}, lambda: 0.0)(entry)            # the bridge's store
    with remote.make_session() as session:
        [step] = session.scalars(select(Step)).all()
    assert step.converged is False and step.target == [1e-3, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert 0 < step.measured_cartesian[0] < 1e-3                                  # held part way
    # where it held, the same in the archive and in the answer (no hold to average)
    assert step.measured_cartesian == answer[0].measured and not answer[0].averaged
    assert step.record["ended_early"] == "cancelled by remote session averages: client gone mid-step"
