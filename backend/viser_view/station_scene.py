"""A station of several boxes in one viser scene: each box at its placement, the specimen between them.

The scene's frame is the station's (m, +z down toward the specimen). Each box
is the one-box drawing of :mod:`backend.viser_view.scene` under a frame of its
own, ``/<id>`` (``/A``, ``/B``...), placed where its placement puts its box
frame: a point x of the box frame (origin at the platform centre, the control
point at v0) is at p + R·(x − v0) in the station, p and R the placement's
position and rotation (:class:`~control_worker.station.frame.Frame`), so the
frame node sits at p − R·v0 turned by R and every node under it keeps its
one-box pose. Each box's telemetry moves its own nodes only; its label (its
id) sits above it and says when its telemetry is missing, the box then drawn
grey where it was: no hub or nothing read yet, or a snapshot left unchanged
for :data:`STALE_S` (the hub replaces it at every read, 100 a second, while the
box's worker publishes; :class:`Freshness`).

The specimen, by the station's ``specimen``:

- none: each box's own column, as for one box, under the box's frame;
- ``cantilever``: one column along the station's z axis from its clamped base
  (the lower segment's length below the middle box) up through the middle
  box's attachment to the top box, each segment bent by the two boxes'
  measured motions in the station's axes (:func:`~backend.viser_view.
  specimen_shape.cantilever_axis`): ``/specimen/footing`` (shared),
  ``/specimen/lower_<i>``, ``/specimen/upper_<i>`` and ``/specimen/label``
  (each viewer's, at its exaggeration);
- ``stiffness-matrix``: a block at each box's attachment point and a link
  between every two of them: ``/specimen/block_<id>``, ``/specimen/link_<id><id>``
  and ``/specimen/label`` (each viewer's; the attachments' motions drawn at the
  viewer's exaggeration).

The boxes' own drawings are unchanged, so a station's update sends what one
box's does for each box, plus the specimen's poses.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from itertools import combinations

import numpy as np
from viser import transforms

from backend.viser_view.placement import member_pose
from backend.viser_view.scene import (FRAME_COLOUR, SPECIMEN_COLOUR, DisplayScene, RigLayout, RigPose,
                                      RigScene)
from backend.viser_view.specimen_shape import SEGMENTS, cantilever_axis, segment_length_m
from control_worker.kinematics import rotation_matrix
from control_worker.station.config import CantileverSpecimen, Placement, StiffnessMatrixSpecimen
from control_worker.station.frame import Frame

_LABEL = "specimen: lateral ×{factor:g}"
_LINK_LABEL = "specimen: motions ×{factor:g}"
BOX_LABEL_SCALE = 1.5           # a box's id, larger than its actuators' names
CAMERA_EXTENT = 0.8             # measured on the two-box screenshot: the boxes fill the view
# A box's snapshot the hub has not replaced for this long is no telemetry: the hub reads
# every 10 ms while the worker's segment is alive, and stops replacing it once the
# worker is gone (a second of writer timeout, then re-attaching fails).
STALE_S = 3.0


def draws_station(station) -> bool:
    """Whether ``station`` (``backend.runtime.station.Station``) is drawn as a station: several
    boxes, or a specimen of the station's; a station of one box with its own is drawn as one box."""
    return station.several or station.config.specimen is not None


def station_snapshots(station) -> dict[str, dict | None]:
    """Each box's latest telemetry snapshot, None where it has none (no hub, nothing read)."""
    return {box_id: None if box.telemetry is None else box.telemetry.latest
            for box_id, box in station.boxes.items()}


class Freshness:
    """Which boxes' snapshots are live: one the hub has left in place for :data:`STALE_S`
    counts as missing (its worker stopped publishing).

    Parameters
    ----------
    clock : callable
        Monotonic seconds.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self._seen: dict[str, tuple[dict, float]] = {}     # box id -> (its snapshot, when first seen)

    def live(self, snapshots: dict[str, dict | None]) -> dict[str, dict | None]:
        """``snapshots`` with the stale ones None."""
        now, live = self.clock(), {}
        for box_id, snapshot in snapshots.items():
            seen = self._seen.get(box_id)
            if snapshot is None:
                self._seen.pop(box_id, None)
            elif seen is None or seen[0] is not snapshot:
                self._seen[box_id] = (snapshot, now)
            elif now - seen[1] >= STALE_S:
                snapshot = None
            live[box_id] = snapshot
        return live


@dataclass(frozen=True)
class PlacedBox:
    """One box of the station as drawn: its id, its one-box layout, its placement."""

    box_id: str
    layout: RigLayout
    placement: Placement

    @cached_property
    def frame(self) -> Frame:
        return Frame(self.placement)

    @property
    def node(self) -> str:
        """Its frame node, and the prefix of its nodes' names."""
        return f"/{self.box_id}"

    @cached_property
    def transform(self) -> tuple[np.ndarray, np.ndarray]:
        """Its box frame in the station: the position p − R·v0 and R as ``(w, x, y, z)``."""
        rotation = self.frame.rotation
        position = self.frame.position - rotation @ np.asarray(self.layout.control_point_m, dtype=float)
        return position, transforms.SO3.from_matrix(rotation).wxyz

    def to_station(self, points_m) -> np.ndarray:
        """Points (N, 3) of its box frame in the station's, m."""
        position, _ = self.transform
        return np.asarray(points_m, dtype=float) @ self.frame.rotation.T + position

    @property
    def attachment_m(self) -> np.ndarray:
        """Its control point at rest in the station (its placement's position), m."""
        return self.frame.position

    @property
    def label_m(self) -> tuple[float, float, float]:
        """Where its label goes, in its box frame: above the middle of its pins in the station
        (toward the station's −z, whichever way the box is turned), m."""
        g = self.layout.geometry
        pins = self.to_station(np.vstack((g.base_pins_m, g.platform_pins_m)))
        low, high = pins.min(axis=0), pins.max(axis=0)
        above = np.array(((low[0] + high[0]) / 2, (low[1] + high[1]) / 2, low[2] - 0.2 * self.layout.size_m))
        position, _ = self.transform
        return tuple(float(v) for v in self.frame.rotation.T @ (above - position))


@dataclass(frozen=True)
class ColumnLayout:
    """The station's cantilever as drawn: its boxes, segment lengths, base and radius."""

    top: str
    middle: str
    lower_m: float
    upper_m: float
    base_m: tuple[float, float, float]
    radius_m: float

    @classmethod
    def of(cls, spec: CantileverSpecimen, boxes: dict[str, PlacedBox]) -> ColumnLayout:
        lower = segment_length_m(spec.segment, spec.lower)
        upper = segment_length_m(spec.segment, spec.upper)
        base = boxes[spec.middle].attachment_m + (0.0, 0.0, lower)
        return cls(spec.top, spec.middle, lower, upper, tuple(base), boxes[spec.top].layout.specimen_radius_m)


@dataclass(frozen=True)
class LinkLayout:
    """The station's stiffness-matrix specimen as drawn: a block at each box, links between them."""

    ids: tuple[str, ...]
    radius_m: float

    @classmethod
    def of(cls, boxes: dict[str, PlacedBox]) -> LinkLayout:
        return cls(tuple(boxes), min(box.layout.specimen_radius_m for box in boxes.values()))

    def links(self, boxes: dict[str, PlacedBox]) -> list[tuple[str, str, float]]:
        """The pairs of boxes linked, with their rest length (m): those apart by more than a
        block's size (a link between coincident attachments is no link)."""
        found = []
        for a, b in combinations(self.ids, 2):
            length = float(np.linalg.norm(boxes[b].attachment_m - boxes[a].attachment_m))
            if length > 4 * self.radius_m:
                found.append((a, b, length))
        return found


@dataclass(frozen=True)
class StationLayout:
    """What a station's scene is built for: its boxes at their placements and its specimen."""

    boxes: tuple[PlacedBox, ...]
    specimen: ColumnLayout | LinkLayout | None

    @classmethod
    def of_station(cls, station) -> StationLayout:
        """From the running station (``backend.runtime.station.Station``): each box's worker
        configuration in force and placement, and the specimen they share (each box's own
        column is not drawn under a shared specimen)."""
        spec = station.config.specimen
        placed = {}
        for box_id, box in station.boxes.items():
            layout = RigLayout.from_config(box.worker_config)
            placed[box_id] = PlacedBox(box_id, layout if spec is None else layout.without_specimen(), box.placement)
        if isinstance(spec, CantileverSpecimen):
            specimen = ColumnLayout.of(spec, placed)
        elif isinstance(spec, StiffnessMatrixSpecimen):
            specimen = LinkLayout.of(placed)
        else:
            specimen = None
        return cls(tuple(placed.values()), specimen)

    @cached_property
    def by_id(self) -> dict[str, PlacedBox]:
        return {box.box_id: box for box in self.boxes}

    def key(self) -> tuple:
        """Equal for layouts that draw the same scene (a rebuild only when it changes)."""
        return (tuple((box.box_id, box.layout.key(), box.placement) for box in self.boxes), self.specimen)

    def _points_m(self) -> np.ndarray:
        """What is drawn, in the station: every box's pins and the specimen's ends, m."""
        points = [box.to_station(np.vstack((box.layout.geometry.base_pins_m, box.layout.geometry.platform_pins_m)))
                  for box in self.boxes]
        for box in self.boxes:
            if box.layout.specimen_height_m is not None:
                points.append(box.to_station([box.layout.specimen_base_m]))
        if isinstance(self.specimen, ColumnLayout):
            points.append(np.array([self.specimen.base_m]))
        return np.vstack(points)

    @property
    def centre_m(self) -> np.ndarray:
        """The middle of what is drawn, m: where the camera looks."""
        points = self._points_m()
        return (points.min(axis=0) + points.max(axis=0)) / 2

    @property
    def size_m(self) -> float:
        """The length the camera stands back by, m: :data:`CAMERA_EXTENT` of the largest extent
        of what is drawn (the boxes fill less of the station's extent than a box's pins fill its own)."""
        return CAMERA_EXTENT * float(np.ptp(self._points_m(), axis=0).max())

    def scene_for(self, scene) -> StationScene:
        return StationScene(scene, self)

    def display_for(self, scene) -> StationDisplay:
        return StationDisplay(scene, self)

    def pose_from(self, snapshots: dict[str, dict | None]) -> StationPose:
        """What each box's snapshot draws (a box without one drawn missing)."""
        poses = {}
        for box in self.boxes:
            snapshot = snapshots.get(box.box_id)
            poses[box.box_id] = (RigPose.missing(box.layout) if snapshot is None
                                 else RigPose.from_status(box.layout, snapshot))
        return StationPose(self, poses)


class StationPose:
    """What the boxes' snapshots put where, computed once for every viewer.

    Parameters
    ----------
    layout : StationLayout
    poses : dict of box id to RigPose
    """

    def __init__(self, layout: StationLayout, poses: dict[str, RigPose]):
        self.layout = layout
        self.boxes = poses
        self._specimens: dict[float, list | None] = {}

    @property
    def present(self) -> bool:
        """Whether any box's telemetry is there."""
        return any(pose.present for pose in self.boxes.values())

    def near(self, other: StationPose) -> bool:
        """Whether every box's pose draws as in ``other`` (:meth:`RigPose.near`)."""
        return (isinstance(other, StationPose) and other.layout is self.layout
                and all(pose.near(other.boxes[box_id]) for box_id, pose in self.boxes.items()))

    def motion(self, box_id: str) -> np.ndarray | None:
        """Box ``box_id``'s measured motion in the station's axes (T·u); None when not known."""
        measured = self.boxes[box_id].measured
        return None if measured is None else self.layout.by_id[box_id].frame.motion_to_station(measured)

    def specimen(self, exaggeration: float) -> list | None:
        """The station specimen's nodes' poses at ``exaggeration``: (midpoint, orientation) per
        column segment, lower first, or per block then per link (midpoint, orientation, stretch);
        None without a station specimen or while a box it needs has no finite pose."""
        if exaggeration not in self._specimens:
            spec = self.layout.specimen
            if isinstance(spec, ColumnLayout):
                self._specimens[exaggeration] = self._column(spec, exaggeration)
            elif isinstance(spec, LinkLayout):
                self._specimens[exaggeration] = self._links(spec, exaggeration)
            else:
                self._specimens[exaggeration] = None
        return self._specimens[exaggeration]

    def _column(self, spec: ColumnLayout, exaggeration: float) -> list | None:
        middle, top = self.motion(spec.middle), self.motion(spec.top)
        if middle is None or top is None:
            return None
        lower, upper = cantilever_axis(spec.base_m, spec.lower_m, spec.upper_m, middle, top, exaggeration)
        return [member_pose(a, b)[:2] for points in (lower, upper) for a, b in zip(points[:-1], points[1:])]

    def _links(self, spec: LinkLayout, exaggeration: float) -> list | None:
        motions = {box_id: self.motion(box_id) for box_id in spec.ids}
        if any(motion is None for motion in motions.values()):
            return None
        at = {box_id: self.layout.by_id[box_id].attachment_m + exaggeration * motion[:3]
              for box_id, motion in motions.items()}
        blocks = [(at[box_id], transforms.SO3.from_matrix(rotation_matrix(*(exaggeration * motion[3:]))).wxyz)
                  for box_id, motion in motions.items()]
        links = []
        for a, b, rest in spec.links(self.layout.by_id):
            midpoint, wxyz, length = member_pose(at[a], at[b])
            links.append((midpoint, wxyz, length / rest))
        return blocks + links


class StationScene:
    """The station's shared nodes in ``scene`` (the server's): each box's frame, drawing and
    label, and the cantilever's footing.

    Parameters
    ----------
    scene : viser.SceneApi
    layout : StationLayout
    """

    def __init__(self, scene, layout: StationLayout):
        self.scene = scene
        self.layout = layout
        self.boxes = {box.box_id: RigScene(scene, box.layout, prefix=box.node) for box in layout.boxes}
        self.frames: dict = {}
        self.labels: dict = {}

    def build(self) -> None:
        """Add every shared node, each box at zero pose (its frame first: its nodes hang from it)."""
        for box in self.layout.boxes:
            position, wxyz = box.transform
            self.frames[box.box_id] = self.scene.add_frame(box.node, show_axes=False, position=tuple(position),
                                                           wxyz=tuple(wxyz))
            self.boxes[box.box_id].build()
            self.labels[box.box_id] = self.scene.add_label(f"{box.node}/label", box.box_id, position=box.label_m,
                                                           anchor="bottom-center",
                                                           font_screen_scale=BOX_LABEL_SCALE)
        spec = self.layout.specimen
        if isinstance(spec, ColumnLayout):
            size = self.layout.by_id[spec.top].layout.size_m
            footing = 8 * spec.radius_m
            self.scene.add_box("/specimen/footing", color=FRAME_COLOUR,
                               dimensions=(footing, footing, 0.04 * size),
                               position=tuple(np.array(spec.base_m) + (0.0, 0.0, 0.02 * size)))

    def update(self, pose: StationPose) -> None:
        """Move each box to its pose; its label says when its telemetry is missing."""
        for box_id, box_scene in self.boxes.items():
            box_pose = pose.boxes[box_id]
            if box_pose.present != box_scene.present:
                self.labels[box_id].text = box_id if box_pose.present else f"{box_id}: no telemetry"
            box_scene.update(box_pose)


class StationDisplay:
    """One viewer's station nodes in ``scene`` (its client's): each box's barrels and own
    column, and the station's specimen, at that viewer's settings.

    Parameters
    ----------
    scene : viser.SceneApi
    layout : StationLayout
    """

    def __init__(self, scene, layout: StationLayout):
        self.scene = scene
        self.layout = layout
        self.boxes = {box.box_id: DisplayScene(scene, box.layout, prefix=box.node) for box in layout.boxes}
        self.specimen_nodes: list = []
        self.specimen_label = None

    def build(self, exaggeration: float) -> None:
        """Add the viewer's nodes, at zero pose."""
        for box_scene in self.boxes.values():
            box_scene.build(exaggeration)
        spec = self.layout.specimen
        if isinstance(spec, ColumnLayout):
            self._build_column(spec)
        elif isinstance(spec, LinkLayout):
            self._build_links(spec)
        self.show_exaggeration(exaggeration)
        at_rest = {box.box_id: RigPose.at_rest(box.layout) for box in self.layout.boxes}
        self.update(StationPose(self.layout, at_rest), "stroke", exaggeration)

    def _build_column(self, spec: ColumnLayout) -> None:
        scene = self.scene
        self.specimen_nodes = [
            scene.add_cylinder(f"/specimen/{part}_{i}", radius=spec.radius_m, height=1.04 * length / SEGMENTS,
                               color=SPECIMEN_COLOUR)
            for part, length in (("lower", spec.lower_m), ("upper", spec.upper_m)) for i in range(SEGMENTS)]
        size = self.layout.by_id[spec.top].layout.size_m
        self.specimen_label = scene.add_label(
            "/specimen/label", "", anchor="center-left",
            position=tuple(np.array(spec.base_m) + (3 * spec.radius_m + 0.06 * size, 0.0, -0.5 * spec.lower_m)))

    def _build_links(self, spec: LinkLayout) -> None:
        scene, r = self.scene, spec.radius_m
        self.specimen_nodes = [scene.add_box(f"/specimen/block_{box_id}", color=SPECIMEN_COLOUR,
                                             dimensions=(4 * r,) * 3)
                               for box_id in spec.ids]
        self.specimen_nodes += [scene.add_cylinder(f"/specimen/link_{a}{b}", radius=r, height=length,
                                                   color=SPECIMEN_COLOUR)
                                for a, b, length in spec.links(self.layout.by_id)]
        first = self.layout.by_id[spec.ids[0]].attachment_m
        self.specimen_label = scene.add_label("/specimen/label", "", anchor="center-left",
                                              position=tuple(first + (0.0, 0.0, 6 * r)))

    def remove(self) -> None:
        """Take the viewer's nodes out of its scene (before a build for another layout)."""
        for box_scene in self.boxes.values():
            box_scene.remove()
        for node in [*self.specimen_nodes, self.specimen_label]:
            if node is not None:
                node.remove()
        self.specimen_nodes, self.specimen_label = [], None

    def show_exaggeration(self, factor: float) -> None:
        """The specimen labels' text (only when the factor changes)."""
        for box_scene in self.boxes.values():
            box_scene.show_exaggeration(factor)
        if self.specimen_label is not None:
            text = _LABEL if isinstance(self.layout.specimen, ColumnLayout) else _LINK_LABEL
            self.specimen_label.text = text.format(factor=factor)

    def update(self, pose: StationPose, mode: str, exaggeration: float) -> None:
        """Move and colour each box's nodes to its pose and the specimen to theirs."""
        for box_id, box_scene in self.boxes.items():
            box_scene.update(pose.boxes[box_id], mode, exaggeration)
        placed = pose.specimen(exaggeration)
        if placed is None:
            return
        for node, where in zip(self.specimen_nodes, placed):
            node.position, node.wxyz = where[0], where[1]
            if len(where) == 3:
                node.scale = (1.0, 1.0, float(where[2]))
