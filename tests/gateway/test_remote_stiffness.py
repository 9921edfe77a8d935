"""The stiffness a remote coordinator is given: the box's own Jacobian, the one entered in the
configuration, or none (refused) — never the simulated specimen's."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from backend.services import remote_control
from control_worker.worker.config import WorkerConfig


class _Reader:
    def __init__(self, stiffness):
        self._snapshot = {"measured_displacement": np.zeros(6), "measured_load": np.zeros(6),
                          "stiffness": np.asarray(stiffness, dtype=float).ravel()}

    def snapshot(self, names=None):
        return self._snapshot


def _state(stiffness, config=None):
    return SimpleNamespace(telemetry=SimpleNamespace(reader=lambda: _Reader(stiffness)),
                           worker_config=config or WorkerConfig())


def test_before_one_is_measured_or_entered_no_stiffness_is_reported_and_asking_is_refused():
    """Never the plant model's: a coordinator is told to measure or enter one."""
    state = _state(np.zeros((6, 6)))
    assert remote_control.measured(state)[2] is None
    with pytest.raises(remote_control.RemoteRefused, match="measure_stiffness"):
        remote_control.stiffness(state)


def test_the_configured_start_and_then_the_boxs_own_jacobian_win():
    configured = (np.eye(6) * 1e6).tolist()
    state = _state(np.zeros((6, 6)), WorkerConfig(mixed_mode={"initial_stiffness": configured}))
    np.testing.assert_array_equal(remote_control.stiffness(state), configured)
    broyden = np.arange(36.0).reshape(6, 6) + 1
    np.testing.assert_array_equal(remote_control.stiffness(_state(broyden)), broyden)
