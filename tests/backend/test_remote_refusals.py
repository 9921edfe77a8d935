"""A worker's refusal reaches a remote coordinator, and a hybrid run's words, once: the
worker's code and its reason, a plain refusal by its reason alone (never "refused: refused:")."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from backend.services import remote_control
from backend.services.remote_control import RemoteRefused
from control_worker.worker.client import WorkerError


class _RefusingBridge:
    def __init__(self, error: WorkerError):
        self.error = error

    def call(self, method, params, while_waiting=None):
        raise self.error


@pytest.mark.parametrize("code, message, said", [
    ("refused", "hydraulic pressure is off; no motion is possible", "hydraulic pressure is off; no motion is possible"),
    ("not-balanced", "balance the box first", "not-balanced: balance the box first"),
])
def test_a_workers_refusal_is_said_once(code, message, said):
    state = SimpleNamespace(bridge=_RefusingBridge(WorkerError(code, message)))
    with pytest.raises(RemoteRefused) as refused:
        remote_control.send(state, "step", {"target": [0.0] * 6})
    assert str(refused.value) == said
