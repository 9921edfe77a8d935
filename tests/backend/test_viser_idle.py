"""The 3D view is silent while nothing moves: the sensors' noise alone sends no updates.

A :class:`ViserView` of its own at the backend's update rate, fed snapshots of a
box at rest with the simulated LVDTs' noise (2 µm, 1e-5 rad standard deviation,
as measured on the virtual box), and a viewer connected as the relay connects,
counting the frames viser sends it.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from api_fixtures import wait_until
from backend.viser_view import service
from backend.viser_view.service import UPDATE_RATE_HZ, ViserView
from control_worker.worker.config import WorkerConfig
from test_viser_view import V0, _snapshot, _Viewer

IDLE_S = 1.5


class _NoisyRest:
    """A box at rest: each read's measured pose is zero plus the LVDTs' noise; ``offset``
    (m, rad) moves it."""

    def __init__(self):
        self.rng = np.random.default_rng(7)
        self.offset = np.zeros(6)
        self.lock = threading.Lock()

    def __call__(self) -> dict:
        with self.lock:
            noise = self.rng.normal(0.0, [2e-6, 2e-6, 2e-6, 1e-5, 1e-5, 1e-5])
            return _snapshot(self.offset + noise, target=self.offset)


class _CountingViewer(_Viewer):
    """A viewer that also counts viser's frames (one frame per atomic update)."""

    def __init__(self, view):
        self.frames = 0
        super().__init__(view)

    def _read(self) -> None:
        original = self.ws.recv

        def counted(*args, **kwargs):
            frame = original(*args, **kwargs)
            self.frames += 1
            return frame

        self.ws.recv = counted
        super()._read()


@pytest.fixture
def noisy_view():
    telemetry = _NoisyRest()
    config = WorkerConfig(control_point_m=V0)
    view = ViserView(0, lambda: config, telemetry, update_rate_hz=UPDATE_RATE_HZ)
    view.start()
    view.telemetry = telemetry
    viewer = _CountingViewer(view)
    yield view, viewer
    viewer.close()
    view.stop()


def _frames_over(viewer, seconds: float) -> int:
    before = viewer.frames
    threading.Event().wait(seconds)
    return viewer.frames - before


def test_a_box_at_rest_sends_the_viewer_no_updates_but_the_keepalive(noisy_view):
    _, viewer = noisy_view
    wait_until(lambda: viewer.frames > 0, 10.0, message="the first update")
    threading.Event().wait(0.3)                            # the viewer's own first update gone out
    frames = _frames_over(viewer, IDLE_S)
    # at most the keep-alives (each a frame for the shared nodes and one for the viewer's);
    # before, every update was sent: ~2 frames per period, 60 in 1.5 s
    assert frames <= 2 * (IDLE_S // service.KEEPALIVE_S + 1), frames


def test_a_move_beyond_the_noise_is_sent_at_once(noisy_view):
    view, viewer = noisy_view
    wait_until(lambda: view._drawn is not None, 10.0, message="the first update")
    before = viewer.frames
    with view.telemetry.lock:
        view.telemetry.offset = np.array([0.5e-3, 0.0, 0.0, 0.0, 0.0, 0.0])      # x +0.5 mm
    wait_until(lambda: view._drawn.measured is not None and view._drawn.measured[0] > 0.4e-3, 5.0,
               message="the moved pose to be drawn")
    wait_until(lambda: viewer.frames >= before + 2, 5.0, message="the move to reach the viewer")
    np.testing.assert_allclose(view.scene.platform.position[0], 0.5e-3, atol=2e-5)


def test_a_new_display_setting_is_drawn_while_the_box_rests(noisy_view):
    view, viewer = noisy_view
    wait_until(lambda: view._drawn is not None, 10.0, message="the first update")
    threading.Event().wait(0.3)
    before = viewer.frames
    viewer.display.set_exaggeration(40.0)
    wait_until(lambda: viewer.display.shows(view._drawn_version), 5.0,
               message="the viewer's nodes to be drawn in its new setting")
    assert viewer.frames > before
