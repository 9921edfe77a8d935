"""The rig in a viser scene: built once per box layout, then moved by poses and colours only.

Nodes (box frame, metres, +z down toward the specimen), shared by every viewer
(:class:`RigScene`, in the server's scene):

- ``/box``: the reaction box (a wire frame around the pins) and the base pins;
- ``/platform``: the platform at its measured pose, with ``/platform/control_point``
  (the control point's axes);
- ``/target``: the target pose, a translucent ghost of the platform;
- ``/actuators/<name>/rod``: each actuator's rod, held at its platform pin along
  the member;
- ``/specimen/footing``: the specimen's fixed base.

and one set per viewer (:class:`DisplayScene`, in that client's own scene),
being what its display settings change:

- ``/actuators/<name>/barrel``: each actuator's barrel, held at its base pin
  along the member, so a stroke slides the rod in it; coloured by stroke or
  force usage (:mod:`backend.viser_view.colours`), as that viewer chose;
- ``/specimen/segment_<i>`` and ``/specimen/label``: the column, drawn deformed
  (:mod:`backend.viser_view.specimen_shape`) with that viewer's exaggeration,
  and the label giving it.

In a station of several boxes each box's nodes carry its id in front
(``/B/platform``...) and hang from its frame (:mod:`backend.viser_view.station_scene`);
a box whose telemetry is missing is drawn grey (:data:`MISSING`), where it was.

A telemetry snapshot becomes one :class:`RigPose`, computed once per update
whatever the number of viewers; the updates only assign positions,
orientations and colours of the nodes the builds made (viser sends nothing for
a value that did not change), and a colour only when it changed: no mesh is
ever sent again for an update.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from backend.viser_view import colours
from backend.viser_view.placement import member_pose, platform_points, platform_transform
from backend.viser_view.specimen_shape import SEGMENTS, column_axis, specimen_height_m
from control_worker.geometry import ACTUATOR_NAMES, Geometry
from control_worker.worker.config import WorkerConfig

BARREL_FRACTION = 0.6       # of the zero-stroke length; barrel + rod cover the member at full stroke
ROD_FRACTION = 0.6
GHOST_OPACITY = 0.25
_STEEL, _ROD, _PLATFORM, _GHOST = (150, 155, 165), (200, 200, 205), (90, 110, 140), (80, 160, 255)
SPECIMEN_COLOUR, FRAME_COLOUR = (190, 170, 140), (120, 120, 120)
MISSING = (175, 175, 175)   # a box without telemetry: its frame, plate, rods and barrels
# What a pose must move to be drawn again (RigPose.near): five times the simulated
# LVDTs' noise at rest (measured: 2 µm and 1e-5 rad standard deviation at the control
# point), well under what a 1 m scene shows.
POSE_STEP_M = 2e-5
POSE_STEP_RAD = 1e-4


@dataclass(frozen=True)
class RigLayout:
    """What a scene is built for: the box the worker runs, its control point and the specimen.

    Parameters
    ----------
    geometry : Geometry
        Pins and ratings (the worker's preset, calibrated if accepted).
    control_point_m : tuple of float
        v0 relative to the platform centre, m.
    specimen_height_m : float or None
        The column's height, m; None: no specimen.
    specimen_radius_m : float
        The radius drawn, m.
    """

    geometry: Geometry
    control_point_m: tuple[float, float, float]
    specimen_height_m: float | None
    specimen_radius_m: float

    @classmethod
    def from_config(cls, config: WorkerConfig) -> RigLayout:
        geometry = config.geometry()
        hardware = config.hardware      # a real specimen's shape is not in the configuration: none drawn
        height = specimen_height_m(hardware.specimen) if hardware.kind == "simulated" else None
        span = float(np.ptp(geometry.base_pins_m[:, 0]))
        return cls(geometry, tuple(config.control_point_m), height, 0.05 * span)

    def without_specimen(self) -> RigLayout:
        """This box without its own column (a station's specimen is drawn instead)."""
        return replace(self, specimen_height_m=None)

    def scene_for(self, scene) -> RigScene:
        """The shared nodes of this layout in ``scene`` (the server's)."""
        return RigScene(scene, self)

    def display_for(self, scene) -> DisplayScene:
        """One viewer's nodes of this layout in ``scene`` (its client's)."""
        return DisplayScene(scene, self)

    def pose_from(self, snapshot: dict | None) -> RigPose | None:
        """What ``snapshot`` draws; None without one (nothing is moved)."""
        return None if snapshot is None else RigPose.from_status(self, snapshot)

    def key(self) -> tuple:
        """Equal for layouts that draw the same scene (a rebuild only when it changes)."""
        g = self.geometry
        return (g.name, g.base_pins_m.tobytes(), g.platform_pins_m.tobytes(), self.control_point_m,
                self.specimen_height_m)

    @property
    def centre_m(self) -> np.ndarray:
        """The middle of what is drawn (pins and specimen), m: where the camera looks."""
        pins = np.vstack((self.geometry.base_pins_m, self.geometry.platform_pins_m))
        low, high = pins.min(axis=0), pins.max(axis=0)
        if self.specimen_height_m is not None:
            high[2] = max(high[2], self.control_point_m[2] + self.specimen_height_m)
        return (low + high) / 2

    @property
    def size_m(self) -> float:
        """A length the drawing scales with: the largest extent of the pins, m."""
        pins = np.vstack((self.geometry.base_pins_m, self.geometry.platform_pins_m))
        return float(np.ptp(pins, axis=0).max())

    @property
    def barrel_lengths_m(self) -> np.ndarray:
        return BARREL_FRACTION * self.geometry.nominal_lengths_m

    @property
    def rod_lengths_m(self) -> np.ndarray:
        return ROD_FRACTION * self.geometry.nominal_lengths_m

    @property
    def plate(self) -> tuple[tuple, tuple]:
        """The platform plate's dimensions and centre (platform frame), m."""
        g, size = self.geometry, self.size_m
        low, high = g.platform_pins_m.min(axis=0), g.platform_pins_m.max(axis=0)
        dimensions = np.maximum(high - low, 0.04 * size) + (0.06 * size, 0.06 * size, 0.0)
        return tuple(dimensions), tuple((low + high) / 2)

    @property
    def specimen_base_m(self) -> np.ndarray:
        """The column's fixed base, m (only with a specimen)."""
        return np.array(self.control_point_m) + (0.0, 0.0, self.specimen_height_m)


def _row(snapshot: dict, name: str) -> np.ndarray:
    """One box's six values of a snapshot signal (the shared memory has a row per box)."""
    return np.asarray(snapshot[name], dtype=float).reshape(-1, 6)[0]


class RigPose:
    """What one snapshot puts where, computed once for every viewer.

    Parameters
    ----------
    layout : RigLayout
    measured_pose, target_pose : array_like, shape (6,)
        Control-point poses (m, rad). A pose that is not finite leaves what it
        would move where it was.
    strokes_m, forces_n : array_like, shape (6,)
        Actuator strokes (m) and forces (N), for the colours.
    present : bool
        False: the box's telemetry is missing; nothing moves and the box is drawn grey.
    """

    def __init__(self, layout: RigLayout, measured_pose, target_pose, strokes_m, forces_n, present: bool = True):
        self.layout = layout
        self.present = present
        measured, target = np.asarray(measured_pose, dtype=float), np.asarray(target_pose, dtype=float)
        self.measured = measured if present and np.all(np.isfinite(measured)) else None
        self.target = target if present and np.all(np.isfinite(target)) else None
        self.strokes_m, self.forces_n = strokes_m, forces_n
        self._colours: dict[str, list[tuple]] = {}
        self._columns: dict[float, list[tuple]] = {}

    @classmethod
    def from_status(cls, layout: RigLayout, snapshot: dict) -> RigPose:
        """From a telemetry snapshot (``measured_displacement``, ``cartesian_target``,
        ``stroke``, ``force``)."""
        return cls(layout, _row(snapshot, "measured_displacement"), _row(snapshot, "cartesian_target"),
                   _row(snapshot, "stroke"), _row(snapshot, "force"))

    @classmethod
    def at_rest(cls, layout: RigLayout) -> RigPose:
        """Every pose and reading zero: what a build draws first."""
        zeros = np.zeros(6)
        return cls(layout, zeros, zeros, zeros, zeros)

    @classmethod
    def missing(cls, layout: RigLayout) -> RigPose:
        """A box without telemetry: left where it was, drawn grey."""
        zeros = np.zeros(6)
        return cls(layout, zeros, zeros, zeros, zeros, present=False)

    def near(self, other: RigPose) -> bool:
        """Whether this pose draws as ``other`` does: measured and target poses within
        :data:`POSE_STEP_M` / :data:`POSE_STEP_RAD` of it (or both not finite alike) and
        the same colour levels in both modes (and both present or both missing)."""
        if self.present != other.present:
            return False
        for mine, theirs in ((self.measured, other.measured), (self.target, other.target)):
            if (mine is None) != (theirs is None):
                return False
            if mine is not None and (np.max(np.abs(mine[:3] - theirs[:3])) > POSE_STEP_M
                                     or np.max(np.abs(mine[3:] - theirs[3:])) > POSE_STEP_RAD):
                return False
        return all(self.colours(mode) == other.colours(mode) for mode in colours.MODES)

    @cached_property
    def members(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None:
        """Per actuator (base pin, platform pin, unit axis base → platform pin,
        orientation); None when the measured pose is not finite."""
        if self.measured is None:
            return None
        g = self.layout.geometry
        pins = platform_points(self.measured, self.layout.control_point_m, g.platform_pins_m)
        found = []
        for base, pin in zip(g.base_pins_m, pins):
            _, wxyz, length = member_pose(base, pin)
            found.append((base, pin, (pin - base) / length, wxyz))
        return found

    def colours(self, mode: str) -> list[tuple]:
        """The barrels' colours in ``mode`` (``"stroke"`` or ``"force"`` usage); grey when missing."""
        if not self.present:
            return [MISSING] * 6
        if mode not in self._colours:
            fractions = colours.usage(mode, self.layout.geometry, self.strokes_m, self.forces_n)
            self._colours[mode] = [colours.usage_colour(float(f)) for f in fractions]
        return self._colours[mode]

    def column(self, exaggeration: float) -> list[tuple] | None:
        """The specimen's segments (midpoint, orientation) drawn at ``exaggeration``;
        None when the measured pose is not finite or there is no specimen."""
        layout = self.layout
        if self.measured is None or layout.specimen_height_m is None:
            return None
        if exaggeration not in self._columns:
            points = column_axis(self.measured, layout.control_point_m, layout.specimen_height_m, exaggeration)
            self._columns[exaggeration] = [member_pose(a, b)[:2] for a, b in zip(points[:-1], points[1:])]
        return self._columns[exaggeration]


class RigScene:
    """The rig's shared nodes in ``scene`` (the server's viser ``SceneApi``).

    Parameters
    ----------
    scene : viser.SceneApi
    layout : RigLayout
    prefix : str
        In front of every node's name: ``""`` for the one box, ``"/B"`` for box B of a station.
    """

    def __init__(self, scene, layout: RigLayout, prefix: str = ""):
        self.scene = scene
        self.layout = layout
        self.prefix = prefix
        self.platform = self.target = self.frame = self.plate = None
        self.rods: list = []
        self.present = True

    def build(self) -> None:
        """Add every shared node, at zero pose."""
        layout, scene = self.layout, self.scene
        g, size = layout.geometry, layout.size_m
        pin_radius = 0.012 * size
        pins = np.vstack((g.base_pins_m, g.platform_pins_m))
        low, high = pins.min(axis=0) - 0.08 * size, pins.max(axis=0) + 0.08 * size
        at = self.prefix
        self.frame = scene.add_box(f"{at}/box/frame", color=FRAME_COLOUR, dimensions=tuple(high - low),
                                   wireframe=True, position=tuple((low + high) / 2))
        for name, pin in zip(ACTUATOR_NAMES, g.base_pins_m):
            scene.add_icosphere(f"{at}/box/pins/{name}", radius=pin_radius, color=_STEEL, position=tuple(pin))
            scene.add_label(f"{at}/box/labels/{name}", name, position=tuple(pin), anchor="bottom-center")

        plate_size, plate_centre = layout.plate
        self.platform = scene.add_frame(f"{at}/platform", show_axes=False)
        self.plate = scene.add_box(f"{at}/platform/plate", color=_PLATFORM, dimensions=plate_size,
                                   position=plate_centre)
        for name, pin in zip(ACTUATOR_NAMES, g.platform_pins_m):
            scene.add_icosphere(f"{at}/platform/pins/{name}", radius=pin_radius, color=_STEEL,
                                position=tuple(pin))
        scene.add_frame(f"{at}/platform/control_point", axes_length=0.25 * size, axes_radius=0.006 * size,
                        position=layout.control_point_m)
        self.target = scene.add_frame(f"{at}/target", show_axes=False)
        scene.add_box(f"{at}/target/plate", color=_GHOST, dimensions=tuple(np.array(plate_size) * 1.02),
                      position=plate_centre, opacity=GHOST_OPACITY, cast_shadow=False, receive_shadow=False)
        self.rods = [scene.add_cylinder(f"{at}/actuators/{name}/rod", radius=0.012 * size,
                                        height=float(length), color=_ROD)
                     for name, length in zip(ACTUATOR_NAMES, layout.rod_lengths_m)]
        if layout.specimen_height_m is not None:
            footing = 8 * layout.specimen_radius_m
            scene.add_box(f"{at}/specimen/footing", color=FRAME_COLOUR,
                          dimensions=(footing, footing, 0.04 * size),
                          position=tuple(layout.specimen_base_m + (0.0, 0.0, 0.02 * size)))
        self.update(RigPose.at_rest(layout))

    def update(self, pose: RigPose) -> None:
        """Move the platform, the ghost and the rods to ``pose``; grey the box while its
        telemetry is missing."""
        if pose.present != self.present:
            self._show_present(pose.present)
        v0 = self.layout.control_point_m
        if pose.target is not None:
            self.target.position, self.target.wxyz = platform_transform(pose.target, v0)
        if pose.measured is None:
            return
        self.platform.position, self.platform.wxyz = platform_transform(pose.measured, v0)
        for rod, length, (_, pin, axis, wxyz) in zip(self.rods, self.layout.rod_lengths_m, pose.members):
            rod.position, rod.wxyz = pin - axis * (length / 2), wxyz

    def _show_present(self, present: bool) -> None:
        """Colour the box as live, or grey with its target ghost hidden (telemetry missing)."""
        self.present = present
        self.frame.color = FRAME_COLOUR if present else MISSING
        self.plate.color = _PLATFORM if present else MISSING
        for rod in self.rods:
            rod.color = _ROD if present else MISSING
        self.target.visible = present


class DisplayScene:
    """One viewer's own nodes in ``scene`` (its client's viser ``SceneApi``): the barrels
    in its colours and the specimen at its exaggeration.

    Parameters
    ----------
    scene : viser.SceneApi
    layout : RigLayout
    prefix : str
        In front of every node's name, as :class:`RigScene`'s.
    """

    def __init__(self, scene, layout: RigLayout, prefix: str = ""):
        self.scene = scene
        self.layout = layout
        self.prefix = prefix
        self.barrels: list = []
        self.segments: list = []
        self.specimen_label = None
        self._colours: list[tuple | None] = [None] * 6

    def build(self, exaggeration: float) -> None:
        """Add the viewer's nodes, at zero pose."""
        layout, scene, size = self.layout, self.scene, self.layout.size_m
        at = self.prefix
        self.barrels = [scene.add_cylinder(f"{at}/actuators/{name}/barrel", radius=0.025 * size,
                                           height=float(length), color=_STEEL)
                        for name, length in zip(ACTUATOR_NAMES, layout.barrel_lengths_m)]
        self._colours = [None] * 6
        if layout.specimen_height_m is not None:
            height, radius = layout.specimen_height_m, layout.specimen_radius_m
            self.segments = [scene.add_cylinder(f"{at}/specimen/segment_{i}", radius=radius,
                                                height=1.04 * height / SEGMENTS, color=SPECIMEN_COLOUR)
                             for i in range(SEGMENTS)]
            self.specimen_label = scene.add_label(
                f"{at}/specimen/label", "", anchor="center-left",
                position=tuple(layout.specimen_base_m + (3 * radius + 0.06 * size, 0.0, -0.5 * height)))
        self.show_exaggeration(exaggeration)
        self.update(RigPose.at_rest(layout), "stroke", exaggeration)

    def remove(self) -> None:
        """Take the viewer's nodes out of its scene (before a build for another layout)."""
        for node in [*self.barrels, *self.segments, self.specimen_label]:
            if node is not None:
                node.remove()
        self.barrels, self.segments, self.specimen_label = [], [], None

    def show_exaggeration(self, factor: float) -> None:
        """The specimen label's text (only when the factor changes)."""
        if self.specimen_label is not None:
            self.specimen_label.text = f"specimen: lateral ×{factor:g}"

    def update(self, pose: RigPose, mode: str, exaggeration: float) -> None:
        """Move the barrels and the specimen to ``pose``; colour the barrels by ``mode``."""
        if pose.members is not None:
            for barrel, length, (base, _, axis, wxyz) in zip(self.barrels, self.layout.barrel_lengths_m,
                                                          pose.members):
                barrel.position, barrel.wxyz = base + axis * (length / 2), wxyz
        column = pose.column(exaggeration)
        if column is not None:
            for segment, (midpoint, wxyz) in zip(self.segments, column):
                segment.position, segment.wxyz = midpoint, wxyz
        for j, colour in enumerate(pose.colours(mode)):
            if colour != self._colours[j]:
                self.barrels[j].color = colour
                self._colours[j] = colour
