"""The 3D view's scene: shared nodes moved by poses only, and each viewer's own display settings.

The tests run a :class:`ViserView` of their own, fed with made-up snapshots,
and connect to viser's port as the backend's relay does (with a ticket from
the view's gate), reading what viser sends each of them.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import viser
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from api_fixtures import wait_until
from backend.viser_view import colours
from backend.viser_view.placement import platform_points, platform_transform
from backend.viser_view.scene import RigPose
from backend.viser_view.service import MAX_VIEWERS, UPDATE_RATE_HZ, ViserView
from backend.viser_view.specimen_shape import column_axis
from control_worker.geometry import preset
from control_worker.simulation.config import SimulatedBoxConfig
from control_worker.worker.config import WorkerConfig
from test_viser_relay import camera_message, encoded, received

PROTOCOL = f"viser-v{viser.__version__}"
POSE_MESSAGES = {"SetPositionMessage", "SetOrientationMessage"}
V0 = (0.0, 0.0, 0.05)


# ---- the scene ---------------------------------------------------------------------------------------
def _snapshot(pose, target=None, strokes=None, forces=None) -> dict:
    """A telemetry snapshot of one box: rows of six, as the shared memory has them."""
    row = lambda values: np.array([values if values is not None else np.zeros(6)], dtype=float)  # noqa: E731
    return {"measured_displacement": row(pose), "cartesian_target": row(target if target is not None else pose),
            "stroke": row(strokes), "force": row(forces)}


class _Telemetry:
    """The latest snapshot, and how often it was read."""

    def __init__(self, snapshot: dict | None):
        self.snapshot, self.reads = snapshot, 0
        self.lock = threading.Lock()

    def __call__(self) -> dict | None:
        with self.lock:
            self.reads += 1
        return self.snapshot


def _start(update_rate_hz: float = 50.0) -> ViserView:
    config = WorkerConfig(control_point_m=V0)
    telemetry = _Telemetry(_snapshot(np.zeros(6)))
    scene_view = ViserView(0, lambda: config, telemetry, update_rate_hz=update_rate_hz)
    scene_view.start()
    scene_view.telemetry = telemetry
    return scene_view


@pytest.fixture
def view():
    scene_view = _start()
    yield scene_view
    scene_view.stop()


class _Viewer:
    """A viser client connected as the backend's relay connects, and what viser sent it."""

    def __init__(self, view: ViserView):
        self.view, self.ticket = view, view.take_seat()
        self.ws = connect(f"ws://127.0.0.1:{view.port}", subprotocols=[PROTOCOL], max_size=None,
                          additional_headers=view.gate.headers(self.ticket), open_timeout=10, ping_interval=None)
        self.messages: list[dict] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.ws.send(camera_message())
        self.display = wait_until(lambda: view._displays.get(view._client_of_ticket.get(self.ticket)), 10.0,
                                  message="viser to give the viewer its display")

    def _read(self) -> None:
        try:
            while True:
                self.messages.extend(received(self.ws.recv()))
        except ConnectionClosed:
            pass

    def close(self) -> None:
        self.ws.close()
        self._reader.join(10.0)
        self.view.leave(self.ticket)


@pytest.fixture
def viewers(view):
    """Viewers of ``view``, closed after the test."""
    opened: list[_Viewer] = []

    def open_one() -> _Viewer:
        opened.append(_Viewer(view))
        return opened[-1]

    yield open_one
    for viewer in opened:
        viewer.close()


def _record_scene_messages(scene, monkeypatch) -> list[str]:
    sent: list[str] = []
    original = scene._queue_scene_message

    def record(message):
        sent.append(type(message).__name__)
        original(message)

    monkeypatch.setattr(scene, "_queue_scene_message", record)
    return sent


def test_viser_binds_loopback_only(view):
    assert view.server.get_host() == "127.0.0.1"
    assert view.port > 0


def test_the_shared_nodes_follow_the_measured_pose_with_poses_only(view, monkeypatch):
    sent = _record_scene_messages(view.server.scene, monkeypatch)
    for pose in ([0.004, -0.002, 0.001, 0.0, 0.01, -0.005], [-0.003, 0.002, 0.0, 0.004, 0.0, 0.002]):
        view.telemetry.snapshot = _snapshot(pose, strokes=[0.0, 0.0, 0.0, 0.024, 0.0, 0.0])
        assert view.refresh()
        position, wxyz = platform_transform(pose, V0)
        np.testing.assert_allclose(view.scene.platform.position, position, atol=1e-12)
        np.testing.assert_allclose(view.scene.platform.wxyz, wxyz, atol=1e-12)
        # each rod's end sits on its platform pin at that pose (Eq. 4.8)
        pins = platform_points(pose, V0, preset("fifth-scale-left").platform_pins_m)
        for j, rod in enumerate(view.scene.rods):
            axis = pins[j] - preset("fifth-scale-left").base_pins_m[j]
            end = rod.position + axis / np.linalg.norm(axis) * view.scene.layout.rod_lengths_m[j] / 2
            np.testing.assert_allclose(end, pins[j], atol=1e-12)
    assert sent, "the updates sent nothing"
    assert set(sent) <= POSE_MESSAGES, set(sent)          # no node added, no mesh sent again


def test_a_viewers_barrels_and_specimen_follow_the_pose_in_its_own_settings(view, viewers, monkeypatch):
    display = viewers().display
    sent = _record_scene_messages(display.client.scene, monkeypatch)
    pose = [0.002, -0.001, 0.0005, 0.0, 0.0, 0.0]
    view.telemetry.snapshot = _snapshot(pose, strokes=[0.0, 0.0, 0.0, 0.024, 0.0, 0.0])
    assert view.refresh()
    geometry = preset("fifth-scale-left")
    pins = platform_points(pose, V0, geometry.platform_pins_m)
    for j, barrel in enumerate(display.nodes.barrels):      # each barrel's end sits on its base pin
        axis = pins[j] - geometry.base_pins_m[j]
        start = barrel.position - axis / np.linalg.norm(axis) * view.scene.layout.barrel_lengths_m[j] / 2
        np.testing.assert_allclose(start, geometry.base_pins_m[j], atol=1e-12)
    assert display.nodes.barrels[3].color == tuple(colours.usage_colour(0.024 / 0.0254))
    top = column_axis(pose, V0, view.scene.layout.specimen_height_m, display.exaggeration)[-2:]
    np.testing.assert_allclose(display.nodes.segments[-1].position, top.mean(axis=0), atol=1e-12)
    # poses and the one colour that changed (Z1 near its stroke limit); no node added
    assert set(sent) <= POSE_MESSAGES | {"SceneNodeUpdateMessage"}, set(sent)
    assert sent.count("SceneNodeUpdateMessage") == 1


def test_the_ghost_shows_the_target_pose(view):
    target = [0.01, 0.0, 0.0, 0.0, 0.0, 0.02]
    view.telemetry.snapshot = _snapshot(np.zeros(6), target=target)
    view.refresh()
    np.testing.assert_allclose(view.scene.target.position, platform_transform(target, V0)[0])
    np.testing.assert_allclose(view.scene.platform.position, platform_transform(np.zeros(6), V0)[0])


def test_a_pose_that_is_not_a_number_leaves_the_platform_where_it_was(view):
    view.telemetry.snapshot = _snapshot([0.002, 0, 0, 0, 0, 0])
    view.refresh()
    before = view.scene.platform.position.copy()
    view.telemetry.snapshot = _snapshot([np.nan, 0, 0, 0, 0, 0])
    view.refresh()
    np.testing.assert_array_equal(view.scene.platform.position, before)
    pose = RigPose(view.scene.layout, [np.nan] * 6, np.zeros(6), np.zeros(6), np.zeros(6))
    assert pose.members is None and pose.column(10.0) is None


def test_nothing_is_read_or_sent_while_nobody_watches(view, monkeypatch):
    reads = view.telemetry.reads
    assert view.viewers() == 0
    threading.Event().wait(0.3)                          # 15 periods of the 50 Hz loop
    assert view.telemetry.reads == reads
    monkeypatch.setattr(view, "viewers", lambda: 1)      # somebody watches: the loop reads and updates
    wait_until(lambda: view.telemetry.reads > reads + 3, 10.0, message="the scene to be updated")


def test_the_scene_is_built_again_only_when_the_box_changes(view, viewers):
    display = viewers().display
    scene, nodes = view.scene, display.nodes
    assert not view.rebuild_if_changed()
    full_scale = WorkerConfig(box=SimulatedBoxConfig(preset="full-scale-right"))
    view.config = lambda: full_scale
    assert view.rebuild_if_changed()
    assert view.scene is not scene and view.scene.layout.geometry.name == "full-scale-right"
    assert display.nodes is not nodes and display.nodes.layout is view.scene.layout   # the viewer's too


# ---- each viewer's display settings ------------------------------------------------------------------------
def test_the_display_settings_are_checked(view, viewers):
    display = viewers().display
    display.set_mode("force")
    display.set_exaggeration(25.0)
    assert display.nodes.specimen_label.text == "specimen: lateral ×25"
    assert (display.colour_by.value, display.slider.value) == ("force usage", 25.0)   # the panel shows it
    for bad in (lambda: display.set_mode("pressure"), lambda: display.set_exaggeration(0.0),
                lambda: display.set_exaggeration(float("nan"))):
        with pytest.raises(ValueError):
            bad()
    assert (display.mode, display.exaggeration) == ("force", 25.0)


def _settled(viewer, quiet_s: float = 0.3, timeout_s: float = 10.0) -> int:
    """How many messages ``viewer`` has heard once none came for ``quiet_s`` (a loaded machine
    delivers a new viewer's panel over a while)."""
    deadline, count, since = time.monotonic() + timeout_s, len(viewer.messages), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.05)
        if len(viewer.messages) != count:
            count, since = len(viewer.messages), time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            break
    return count


def test_a_viewers_controls_change_its_own_view_only(view, viewers):
    one, other = viewers(), viewers()
    slider = next(m for m in one.messages if m["type"] == "GuiSliderMessage" and
                  m["uuid"] == one.display.slider._impl.uuid)
    assert slider["uuid"] != other.display.slider._impl.uuid          # each has its own
    assert not any(m.get("uuid") == slider["uuid"] for m in other.messages)
    heard = _settled(other)         # its own panel (whose dropdown lists "force usage") all in
    one.ws.send(encoded(viser._messages.GuiUpdateMessage(slider["uuid"], {"value": 40.0})))
    one.ws.send(encoded(viser._messages.GuiUpdateMessage(one.display.colour_by._impl.uuid,
                                                         {"value": "force usage"})))
    wait_until(lambda: (one.display.exaggeration, one.display.mode) == (40.0, "force"), 10.0,
               message="the viewer's own settings to change")
    view.telemetry.snapshot = _snapshot([0.002, 0, 0, 0, 0, 0], forces=[0, 0, 0, 0, 0, 0])
    view.refresh()
    wait_until(lambda: any("×40" in str(m.get("updates", "")) for m in one.messages), 10.0,
               message="the viewer's label to show ×40")
    assert (other.display.exaggeration, other.display.mode) == (10.0, "stroke")
    assert other.display.nodes.specimen_label.text == "specimen: lateral ×10"
    assert not any("×40" in str(m) or "force usage" in str(m) for m in other.messages[heard:])


# ---- the gate and the cap on viewers ---------------------------------------------------------------------
def test_a_ticket_lets_one_connection_in_and_the_tickets_are_capped(view, viewers):
    first = viewers()
    with pytest.raises(InvalidStatus) as refused:       # the same ticket again
        connect(f"ws://127.0.0.1:{view.port}", subprotocols=[PROTOCOL],
                additional_headers=view.gate.headers(first.ticket), open_timeout=10)
    assert refused.value.response.status_code == 403
    seats = [view.take_seat() for _ in range(MAX_VIEWERS - 1)]
    assert None not in seats and view.take_seat() is None           # all out
    view.leave(seats.pop())
    assert view.take_seat() is not None


@pytest.mark.timing
def test_an_update_for_the_most_viewers_keeps_the_update_thread_bounded():
    """The update thread's own CPU time per update (wall time on a shared machine is mostly
    waiting for the GIL), with 1 and with the most viewers, against the update period."""
    view = _start(update_rate_hz=1.0)                  # its own thread nearly idle: the test updates
    try:
        opened = []
        cost_ms = {}
        for count in (1, MAX_VIEWERS):
            while len(opened) < count:
                opened.append(_Viewer(view))
            for k in range(40):
                view.telemetry.snapshot = _snapshot(np.full(6, 1e-4 * (k % 7)), strokes=np.full(6, 1e-3 * k))
                if k == 10:
                    started = time.thread_time()
                view.refresh()
            cost_ms[count] = (time.thread_time() - started) / 30 * 1e3
        print(f"\nscene update CPU: {cost_ms[1]:.2f} ms with 1 viewer, {cost_ms[MAX_VIEWERS]:.2f} ms with "
              f"{MAX_VIEWERS}; period {1e3 / UPDATE_RATE_HZ:.0f} ms")
        assert cost_ms[MAX_VIEWERS] < 0.5 * 1e3 / UPDATE_RATE_HZ
    finally:
        for viewer in opened:
            viewer.close()
        view.stop()


def test_a_port_out_of_range_is_refused():
    with pytest.raises(ValueError, match="port"):
        ViserView(70000, WorkerConfig, lambda: None)


# ---- colours and the specimen's shape ---------------------------------------------------------------
def test_colours_go_from_green_to_red_with_stroke_or_force_usage():
    geometry = preset("fifth-scale-left")
    strokes = geometry.stroke_limit_m * np.array([0.0, 0.5, 0.95, -0.95, 0.2, 0.0])
    forces = geometry.force_capacity_n * np.array([0.95, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(colours.usage("stroke", geometry, strokes, forces), np.abs(strokes) /
                               geometry.stroke_limit_m)
    assert colours.usage("force", geometry, strokes, forces)[0] == pytest.approx(0.95)
    green, amber, red = colours.usage_colour(0.0), colours.usage_colour(0.5), colours.usage_colour(0.95)
    assert green[1] > green[0] and red[0] > red[1] and amber[0] > green[0]
    assert colours.usage_colour(float("nan")) == red
    assert colours.usage_colour(0.501) == colours.usage_colour(0.5)          # quantised: no flicker
    with pytest.raises(ValueError):
        colours.usage("pressure", geometry, strokes, forces)


def test_the_specimen_is_straight_at_rest_and_bent_by_the_lateral_displacement():
    v0, height = np.array([0.0, 0.0, 0.05]), 0.3
    rest = column_axis(np.zeros(6), v0, height, 10.0)
    np.testing.assert_allclose(rest[:, :2], 0.0)
    np.testing.assert_allclose(rest[0], v0 + (0, 0, height))
    np.testing.assert_allclose(rest[-1], v0)
    bent = column_axis([0.002, -0.001, 0.0005, 0.0, 0.0, 0.0], v0, height, 10.0)
    np.testing.assert_allclose(bent[0], rest[0])                               # the base is fixed
    np.testing.assert_allclose(bent[-1], v0 + (0.02, -0.01, 0.0005))          # lateral ×10, axial true
    assert np.all(np.diff(bent[:, 0]) >= 0)                                    # one way, double curvature
