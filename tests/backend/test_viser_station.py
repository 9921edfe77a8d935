"""The 3D view of a station: every box at its placement, moved by its own telemetry, the specimen between them.

The tests run a :class:`ViserView` of their own on a real
``backend.runtime.station.Station`` (box A's runtime objects in a stand-in of the
application's state, B's its own), fed with made-up snapshots, and read the
nodes' poses; a viewer connects as the backend's relay does for the nodes that
are each viewer's own.
"""

from __future__ import annotations

import types

import numpy as np
import pytest
from viser import transforms

from backend.core.config import Settings
from backend.runtime.station import Station
from backend.viser_view import station_scene
from backend.viser_view.placement import platform_transform
from backend.viser_view.scene import MISSING, RigScene
from backend.viser_view.service import ViserView
from backend.viser_view.specimen_shape import cantilever_axis, segment_axis, segment_length_m
from backend.viser_view.station_scene import StationScene
from control_worker.kinematics import rotation_matrix
from control_worker.station.config import StationConfig
from control_worker.station.frame import Frame
from control_worker.worker.config import WorkerConfig
from test_viser_view import POSE_MESSAGES, _snapshot, _Viewer

V0 = (0.0, 0.0, 0.05)
B_PLACEMENT = {"position_m": [1.5, 0.0, 0.0], "rotation_rad": [0.0, 0.0, 1.5708]}
PIER_M = segment_length_m("rc-pier", {})


class _Hub:
    """A telemetry hub's stand-in: ``latest`` is a new snapshot at every read (the hub's
    reads replace it 100 times a second) of what the test set, None once set None."""

    def __init__(self):
        self.snapshot: dict | None = _snapshot(np.zeros(6))

    @property
    def latest(self) -> dict | None:
        return None if self.snapshot is None else dict(self.snapshot)

    @latest.setter
    def latest(self, snapshot: dict | None) -> None:
        self.snapshot = snapshot


def _station(tmp_path, boxes, specimen=None) -> Station:
    """A running station's stand-in: the real Station, box A's objects in a made-up application
    state, each box's telemetry a stand-in hub."""
    config = StationConfig.model_validate({"name": "two", "boxes": boxes, "specimen": specimen})
    state = types.SimpleNamespace(worker_config=config.box("A").worker, telemetry=None)
    station = Station(config, Settings(data_dir=tmp_path), state)
    for box in station.boxes.values():
        box.telemetry = _Hub()
    return station


def _view(station: Station) -> ViserView:
    view = ViserView(0, lambda: station.box("A").worker_config, lambda: station.box("A").telemetry.latest,
                     update_rate_hz=1.0, station=lambda: station)      # its own thread nearly idle
    view.start()
    return view


@pytest.fixture
def two_boxes(tmp_path):
    worker = WorkerConfig(control_point_m=V0).model_dump(mode="json")
    station = _station(tmp_path, [{"id": "A", "worker": worker},
                                  {"id": "B", "worker": worker, "placement": B_PLACEMENT}])
    view = _view(station)
    yield station, view
    view.stop()


def _record_messages(scene, monkeypatch) -> list[tuple[str, str]]:
    """What ``scene`` sends from now on: (message type, node name)."""
    sent: list[tuple[str, str]] = []
    original = scene._queue_scene_message

    def record(message):
        sent.append((type(message).__name__, getattr(message, "name", "")))
        original(message)

    monkeypatch.setattr(scene, "_queue_scene_message", record)
    return sent


def _world(scene, frame_name: str, local) -> tuple[np.ndarray, np.ndarray]:
    """A node's pose in the station: its parent frame ``frame_name`` composed with its own."""
    frame = scene._handle_from_node_name[frame_name]
    parent = transforms.SE3.from_rotation_and_translation(transforms.SO3(frame.wxyz), frame.position)
    child = transforms.SE3.from_rotation_and_translation(transforms.SO3(local.wxyz), local.position)
    world = parent @ child
    return world.translation(), world.rotation().as_matrix()


def test_each_box_is_drawn_at_its_placement_and_moved_by_its_own_pose(two_boxes):
    station, view = two_boxes
    assert isinstance(view.scene, StationScene) and set(view.scene.boxes) == {"A", "B"}
    pose = np.array([0.004, -0.002, 0.001, 0.0, 0.01, -0.005])
    station.box("B").telemetry.latest = _snapshot(pose)
    assert view.refresh()
    frame = Frame(station.box("B").placement)
    expected = frame.to_station(pose)
    # B's platform: its control point (v0 in the platform frame) where B's frame puts its pose
    position, rotation = _world(view.server.scene, "/B", view.scene.boxes["B"].platform)
    np.testing.assert_allclose(position + rotation @ V0, expected[:3], atol=1e-9)
    np.testing.assert_allclose(rotation, frame.rotation @ rotation_matrix(*pose[3:]), atol=1e-9)
    # at rest, B's control point is its placement's position; A's, its own (the identity placement)
    station.box("B").telemetry.latest = _snapshot(np.zeros(6))
    view.refresh()
    position, rotation = _world(view.server.scene, "/B", view.scene.boxes["B"].platform)
    np.testing.assert_allclose(position + rotation @ V0, B_PLACEMENT["position_m"], atol=1e-12)
    position, rotation = _world(view.server.scene, "/A", view.scene.boxes["A"].platform)
    np.testing.assert_allclose(position + rotation @ V0, 0.0, atol=1e-12)
    assert view.scene.labels["B"].text == "B" and view.scene.labels["A"].text == "A"


def test_a_turned_boxs_label_is_above_it_in_the_station(tmp_path):
    worker = WorkerConfig(control_point_m=V0).model_dump(mode="json")
    side = {"position_m": [0.0, 0.0, 0.0], "rotation_rad": [0.0, -1.5708, 0.0]}     # its +z along the station's −x
    station = _station(tmp_path, [{"id": "A", "worker": worker}, {"id": "B", "worker": worker, "placement": side}])
    view = _view(station)
    try:
        box = view.scene.layout.by_id["B"]
        label, _ = _world(view.server.scene, "/B", view.scene.labels["B"])
        pins = box.to_station(np.vstack((box.layout.geometry.base_pins_m, box.layout.geometry.platform_pins_m)))
        assert label[2] < pins[:, 2].min()                              # above: toward the station's −z
        assert pins[:, 0].min() < label[0] < pins[:, 0].max()
    finally:
        view.stop()


def test_moving_one_box_moves_only_its_nodes(two_boxes, monkeypatch):
    station, view = two_boxes
    viewer = _Viewer(view)
    try:
        view.refresh()
        shared = _record_messages(view.server.scene, monkeypatch)
        own = _record_messages(viewer.display.client.scene, monkeypatch)
        a_platform = view.scene.boxes["A"].platform.position.copy()
        pose = [0.003, 0.001, 0.0, 0.0, 0.0, 0.004]
        station.box("B").telemetry.latest = _snapshot(pose, strokes=[0.0, 0.0, 0.0, 0.024, 0.0, 0.0])
        assert view.refresh()
        np.testing.assert_allclose(view.scene.boxes["B"].platform.position, platform_transform(pose, V0)[0])
        np.testing.assert_array_equal(view.scene.boxes["A"].platform.position, a_platform)
        barrels = viewer.display.nodes.boxes["B"].barrels
        assert barrels[3].color != viewer.display.nodes.boxes["A"].barrels[3].color     # B's Z1 near its limit
        moved = {name for _, name in shared + own}
        assert moved and all(name.startswith("/B/") for name in moved), sorted(moved)
        assert {kind for kind, _ in shared} <= POSE_MESSAGES           # no node added, no mesh sent again
        assert {kind for kind, _ in own} <= POSE_MESSAGES | {"SceneNodeUpdateMessage"}
    finally:
        viewer.close()


def test_a_box_without_telemetry_is_greyed_where_it_was_and_comes_back(two_boxes):
    station, view = two_boxes
    station.box("B").telemetry.latest = _snapshot([0.002, 0, 0, 0, 0, 0])
    view.refresh()
    before = view.scene.boxes["B"].platform.position.copy()
    station.box("B").telemetry.latest = None
    assert view.refresh()                                   # A's telemetry is there
    b, a = view.scene.boxes["B"], view.scene.boxes["A"]
    assert b.plate.color == MISSING and all(rod.color == MISSING for rod in b.rods) and not b.target.visible
    assert view.scene.labels["B"].text == "B: no telemetry"
    np.testing.assert_array_equal(b.platform.position, before)
    assert a.plate.color != MISSING and view.scene.labels["A"].text == "A"
    station.box("A").telemetry.latest = None
    assert not view.refresh()                               # nobody's: nothing new, both grey
    assert a.plate.color == MISSING
    station.box("B").telemetry.latest = _snapshot(np.zeros(6))
    view.refresh()
    assert b.plate.color != MISSING and b.target.visible and view.scene.labels["B"].text == "B"


def test_a_box_whose_snapshot_is_no_longer_replaced_is_greyed(two_boxes, monkeypatch):
    """A worker gone: its hub keeps its last snapshot and stops replacing it."""
    station, view = two_boxes
    now = [1000.0]
    monkeypatch.setattr(view.freshness, "clock", lambda: now[0])
    stopped = types.SimpleNamespace(latest=_snapshot([0.001, 0, 0, 0, 0, 0]))
    station.box("B").telemetry = stopped
    view.refresh()
    now[0] += station_scene.STALE_S - 0.1
    view.refresh()
    assert view.scene.boxes["B"].present
    now[0] += 0.2
    view.refresh()
    assert not view.scene.boxes["B"].present and view.scene.labels["B"].text == "B: no telemetry"
    assert view.scene.boxes["A"].present                       # A's hub replaces its snapshot
    stopped.latest = _snapshot([0.001, 0, 0, 0, 0, 0])          # B's worker back
    view.refresh()
    assert view.scene.boxes["B"].present


def test_a_box_whose_telemetry_is_missing_has_grey_barrels(two_boxes):
    station, view = two_boxes
    viewer = _Viewer(view)
    try:
        station.box("B").telemetry = None                   # no hub at all
        view.refresh()
        assert all(barrel.color == MISSING for barrel in viewer.display.nodes.boxes["B"].barrels)
        assert all(barrel.color != MISSING for barrel in viewer.display.nodes.boxes["A"].barrels)
    finally:
        viewer.close()


def test_a_station_of_one_box_is_drawn_as_one_box(tmp_path):
    station = _station(tmp_path, [{"id": "A", "worker": WorkerConfig(control_point_m=V0).model_dump(mode="json")}])
    view = _view(station)
    config = WorkerConfig(control_point_m=V0)
    alone = ViserView(0, lambda: config, lambda: _snapshot(np.zeros(6)), update_rate_hz=1.0)   # no station
    alone.start()
    try:
        assert isinstance(view.scene, RigScene) and view.scene.prefix == ""
        nodes, today = view.server.scene._handle_from_node_name, alone.server.scene._handle_from_node_name
        assert set(nodes) == set(today) and "/platform" in nodes
        for name, node in nodes.items():
            np.testing.assert_array_equal(node.position, today[name].position)
    finally:
        view.stop()
        alone.stop()


# ---- the station's specimen -------------------------------------------------------------------------------
def test_the_cantilever_is_one_column_from_its_base_through_the_middle_box_to_the_top(tmp_path):
    worker = WorkerConfig(control_point_m=V0).model_dump(mode="json")
    station = _station(tmp_path, [{"id": "A", "worker": worker, "placement": {"position_m": [0.0, 0.0, -PIER_M]}},
                                  {"id": "B", "worker": worker}],
                       specimen={"kind": "cantilever", "top": "A", "middle": "B"})
    view = _view(station)
    viewer = _Viewer(view)
    try:
        nodes = viewer.display.nodes
        assert all(box.segments == [] for box in nodes.boxes.values())      # no box's own column
        assert len(nodes.specimen_nodes) == 16 and "/specimen/footing" in view.server.scene._handle_from_node_name
        middle, top = np.array([0.002, 0.0, 0.0, 0.0, 0.0, 0.0]), np.array([0.003, -0.001, 0.0, 0.0, 0.0, 0.0])
        station.box("B").telemetry.latest = _snapshot(middle)
        station.box("A").telemetry.latest = _snapshot(top)
        view.refresh()
        factor = viewer.display.exaggeration
        lower, upper = cantilever_axis((0.0, 0.0, PIER_M), PIER_M, PIER_M, middle, top, factor)
        np.testing.assert_allclose(nodes.specimen_nodes[0].position, lower[:2].mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(nodes.specimen_nodes[-1].position, upper[-2:].mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(lower[-1], (factor * 0.002, 0.0, 0.0), atol=1e-12)     # at the middle box
        np.testing.assert_allclose(upper[-1], (factor * 0.003, -factor * 0.001, -PIER_M), atol=1e-12)  # the top
        assert nodes.specimen_label.text == "specimen: lateral ×10"
        drawn = [node.position.copy() for node in nodes.specimen_nodes]
        station.box("B").telemetry.latest = None                 # the middle box's telemetry gone
        station.box("A").telemetry.latest = _snapshot(np.zeros(6))
        view.refresh()
        for node, before in zip(nodes.specimen_nodes, drawn):   # the column stays as it was drawn
            np.testing.assert_array_equal(node.position, before)
        assert not view.scene.boxes["B"].present and view.scene.boxes["A"].present
    finally:
        viewer.close()
        view.stop()


def test_the_cantilever_joins_its_segments_smoothly_and_is_clamped_at_its_base():
    base, length = np.array([0.0, 0.0, 0.6]), 0.3
    middle, top = np.array([0.002, 0.0, 0.0, 0.0, -0.01, 0.0]), np.array([0.004, 0.0, 0.0005, 0.0, -0.01, 0.0])
    lower, upper = cantilever_axis(base, length, length, middle, top, 1.0, segments=200)
    np.testing.assert_allclose(lower[0], base)
    np.testing.assert_allclose(lower[-1], upper[0])                              # continuous
    slope = lambda points, at: (points[at + 1, 0] - points[at, 0]) / (points[at, 2] - points[at + 1, 2])  # noqa: E731
    assert abs(slope(lower, 0)) < 1e-2 * 0.01              # clamped: the base's slope ~0 (one step's difference)
    assert slope(lower, -2) == pytest.approx(0.01, rel=2e-2)                     # −θy at the middle box
    assert slope(upper, 0) == pytest.approx(slope(lower, -2), rel=3e-2)          # no kink at the joint
    np.testing.assert_allclose(upper[-1], (0.004, 0.0, 0.0005), atol=1e-15)      # axial true at the top
    # a segment with both ends at rest is straight
    np.testing.assert_allclose(segment_axis(base, length, np.zeros(6), np.zeros(6), 10.0)[:, :2], 0.0)


def test_a_stiffness_matrix_specimen_is_a_block_at_each_box_and_a_link_between_them(tmp_path):
    worker = WorkerConfig(control_point_m=V0).model_dump(mode="json")
    station = _station(tmp_path, [{"id": "A", "worker": worker}, {"id": "B", "worker": worker,
                                                                   "placement": B_PLACEMENT}],
                       specimen={"kind": "stiffness-matrix", "stiffness": np.eye(12).tolist()})
    view = _view(station)
    viewer = _Viewer(view)
    try:
        block_a, block_b, link = viewer.display.nodes.specimen_nodes
        np.testing.assert_allclose(block_b.position, B_PLACEMENT["position_m"], atol=1e-12)
        np.testing.assert_allclose(link.position, (0.75, 0.0, 0.0), atol=1e-12)
        station.box("B").telemetry.latest = _snapshot([0.001, 0.0, 0.0, 0.0, 0.0, 0.0])   # B's x: station y
        view.refresh()
        factor = viewer.display.exaggeration
        np.testing.assert_allclose(block_b.position, (1.5, factor * 0.001, 0.0), atol=1e-6)
        np.testing.assert_allclose(block_a.position, 0.0, atol=1e-12)
        np.testing.assert_allclose(link.position, (0.75, factor * 0.0005, 0.0), atol=1e-6)
        assert link.scale[2] == pytest.approx(np.hypot(1.5, factor * 0.001) / 1.5)
    finally:
        viewer.close()
        view.stop()
