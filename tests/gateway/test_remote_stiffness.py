"""The stiffness a remote coordinator is given before the box has one of its own."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from backend.services import remote_control
from control_worker.simulation.specimens import make_specimen
from control_worker.worker.config import WorkerConfig


class _Reader:
    def __init__(self, stiffness):
        self._snapshot = {"measured_displacement": np.zeros(6), "measured_load": np.zeros(6),
                          "stiffness": np.asarray(stiffness, dtype=float).ravel()}

    def snapshot(self):
        return self._snapshot


def _state(stiffness, config=None):
    return SimpleNamespace(telemetry=SimpleNamespace(reader=lambda: _Reader(stiffness)),
                           worker_config=config or WorkerConfig())


def test_before_the_first_mixed_step_the_specimens_elastic_stiffness_is_reported():
    # genericClient would get a zero tangent (a singular first step) from a fresh server
    _, _, stiffness = remote_control.measured(_state(np.zeros((6, 6))))
    np.testing.assert_array_equal(stiffness, make_specimen("rc-pier").elastic_stiffness())


def test_the_configured_start_and_then_the_boxs_own_jacobian_win():
    configured = (np.eye(6) * 1e6).tolist()
    _, _, stiffness = remote_control.measured(_state(np.zeros((6, 6)), WorkerConfig(initial_stiffness=configured)))
    np.testing.assert_array_equal(stiffness, configured)
    broyden = np.arange(36.0).reshape(6, 6) + 1
    _, _, stiffness = remote_control.measured(_state(broyden))
    np.testing.assert_array_equal(stiffness, broyden)
