"""A remote call that reads the worker's shared memory while another thread re-attaches after
a worker restart (it closed the reader this call took) reads again from the fresh reader; a
second failure is a refusal in words, never a TypeError. Real shared-memory segments."""

from __future__ import annotations

import uuid
from types import SimpleNamespace

import numpy as np
import pytest

from backend.services import remote_control
from backend.services.remote_control import RemoteRefused
from control_worker.worker.config import WorkerConfig
from control_worker.worker.shared_state import SharedStateReader, SharedStateWriter

POSE = [1e-4, 0.0, 0.0, 0.0, 0.0, 0.0]


class _Telemetry:
    """Hands out ``readers`` in turn, the last one for good (as the hub re-attaches)."""

    def __init__(self, *readers):
        self.readers = list(readers)

    def reader(self):
        return self.readers.pop(0) if len(self.readers) > 1 else self.readers[0]


@pytest.fixture()
def segment():
    writer = SharedStateWriter.create(f"lbcb-test-{uuid.uuid4().hex[:8]}", boxes=1)
    writer.publish({"measured_displacement": np.array([POSE]), "measured_load": np.zeros((1, 6))})
    yield writer
    writer.close()


def test_a_reader_closed_by_another_thread_is_read_again_fresh(segment):
    closed, fresh = SharedStateReader.attach(segment.name), SharedStateReader.attach(segment.name)
    closed.close()                                  # the hub's thread re-attached meanwhile
    try:
        state = SimpleNamespace(telemetry=_Telemetry(closed, fresh), worker_config=WorkerConfig())
        pose, loads, _ = remote_control.measured(state)
        assert pose == POSE and loads == [0.0] * 6
    finally:
        fresh.close()


def test_a_second_failure_is_refused_in_words(segment):
    first, second = SharedStateReader.attach(segment.name), SharedStateReader.attach(segment.name)
    first.close(), second.close()
    state = SimpleNamespace(telemetry=_Telemetry(first, second), worker_config=WorkerConfig())
    with pytest.raises(RemoteRefused, match="the control worker restarted or stalled: its state cannot be read"):
        remote_control.measured(state)
