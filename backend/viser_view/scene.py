"""The rig in a viser scene: built once per box layout, then moved by poses and colours only.

Nodes (box frame, metres, +z down toward the specimen):

- ``/box``: the reaction box (a wire frame around the pins) and the base pins;
- ``/platform``: the platform at its measured pose, with ``/platform/control_point``
  (the control point's axes);
- ``/target``: the target pose, a translucent ghost of the platform;
- ``/actuators/<name>/barrel`` and ``/rod``: each actuator as a barrel held at its
  base pin and a rod held at its platform pin, both along the member, so a
  stroke slides one in the other; the barrel is coloured by stroke or force
  usage (:mod:`backend.viser_view.colours`);
- ``/specimen``: the column, drawn deformed (:mod:`backend.viser_view.specimen_shape`)
  as segments placed along its axis, with a label giving the exaggeration.

:meth:`RigScene.update` only assigns positions, orientations and colours of the
nodes :meth:`RigScene.build` made, and a colour only when it changed: no mesh is
ever sent again for an update.
"""

from __future__ import annotations

from dataclasses import dataclass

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
_SPECIMEN, _FRAME = (190, 170, 140), (120, 120, 120)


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


def _row(snapshot: dict, name: str) -> np.ndarray:
    """One box's six values of a snapshot signal (the shared memory has a row per box)."""
    return np.asarray(snapshot[name], dtype=float).reshape(-1, 6)[0]


class RigScene:
    """The rig's nodes in ``scene`` (a viser ``SceneApi``).

    Parameters
    ----------
    scene : viser.SceneApi
    layout : RigLayout
    """

    def __init__(self, scene, layout: RigLayout):
        self.scene = scene
        self.layout = layout
        self.platform = self.target = self.specimen_label = None
        self.barrels: list = []
        self.rods: list = []
        self.segments: list = []
        self._barrel_lengths = self._rod_lengths = np.zeros(6)
        self._colours: list[tuple | None] = [None] * 6

    # ---- built once ------------------------------------------------------------------
    def build(self) -> None:
        """Add every node, at zero pose."""
        layout, scene = self.layout, self.scene
        g, size = layout.geometry, layout.size_m
        pin_radius = 0.012 * size
        pins = np.vstack((g.base_pins_m, g.platform_pins_m))
        low, high = pins.min(axis=0) - 0.08 * size, pins.max(axis=0) + 0.08 * size
        scene.add_box("/box/frame", color=_FRAME, dimensions=tuple(high - low), wireframe=True,
                      position=tuple((low + high) / 2))
        for name, pin in zip(ACTUATOR_NAMES, g.base_pins_m):
            scene.add_icosphere(f"/box/pins/{name}", radius=pin_radius, color=_STEEL, position=tuple(pin))
            scene.add_label(f"/box/labels/{name}", name, position=tuple(pin), anchor="bottom-center")

        plate_low, plate_high = g.platform_pins_m.min(axis=0), g.platform_pins_m.max(axis=0)
        plate_size = np.maximum(plate_high - plate_low, 0.04 * size) + (0.06 * size, 0.06 * size, 0.0)
        plate_centre = tuple((plate_low + plate_high) / 2)
        self.platform = scene.add_frame("/platform", show_axes=False)
        scene.add_box("/platform/plate", color=_PLATFORM, dimensions=tuple(plate_size), position=plate_centre)
        for name, pin in zip(ACTUATOR_NAMES, g.platform_pins_m):
            scene.add_icosphere(f"/platform/pins/{name}", radius=pin_radius, color=_STEEL, position=tuple(pin))
        scene.add_frame("/platform/control_point", axes_length=0.25 * size, axes_radius=0.006 * size,
                        position=layout.control_point_m)
        self.target = scene.add_frame("/target", show_axes=False)
        scene.add_box("/target/plate", color=_GHOST, dimensions=tuple(plate_size * 1.02), position=plate_centre,
                      opacity=GHOST_OPACITY, cast_shadow=False, receive_shadow=False)

        lengths = g.nominal_lengths_m
        self._barrel_lengths, self._rod_lengths = BARREL_FRACTION * lengths, ROD_FRACTION * lengths
        for j, name in enumerate(ACTUATOR_NAMES):
            self.barrels.append(scene.add_cylinder(f"/actuators/{name}/barrel", radius=0.025 * size,
                                                   height=float(self._barrel_lengths[j]), color=_STEEL))
            self.rods.append(scene.add_cylinder(f"/actuators/{name}/rod", radius=0.012 * size,
                                                height=float(self._rod_lengths[j]), color=_ROD))
        self._colours = [None] * 6

        if layout.specimen_height_m is not None:
            height = layout.specimen_height_m
            base = np.array(layout.control_point_m) + (0.0, 0.0, height)
            scene.add_box("/specimen/footing", color=_FRAME, position=tuple(base + (0.0, 0.0, 0.02 * size)),
                          dimensions=(8 * layout.specimen_radius_m, 8 * layout.specimen_radius_m, 0.04 * size))
            self.segments = [scene.add_cylinder(f"/specimen/segment_{i}", radius=layout.specimen_radius_m,
                                                height=1.04 * height / SEGMENTS, color=_SPECIMEN)
                             for i in range(SEGMENTS)]
            self.specimen_label = scene.add_label("/specimen/label", "", anchor="center-left",
                                                  position=tuple(base + (3 * layout.specimen_radius_m
                                                                        + 0.06 * size, 0.0, -0.5 * height)))
        self.update(np.zeros(6), np.zeros(6), np.zeros(6), np.zeros(6), "stroke", 1.0)

    def show_exaggeration(self, factor: float) -> None:
        """The specimen label's text (only when the factor changes)."""
        if self.specimen_label is not None:
            self.specimen_label.text = f"specimen: lateral ×{factor:g}"

    # ---- every update ----------------------------------------------------------------
    def update(self, measured_pose, target_pose, strokes_m, forces_n, mode: str, exaggeration: float) -> None:
        """Move the platform, the ghost, the actuators and the specimen; recolour the barrels.

        Parameters
        ----------
        measured_pose, target_pose : array_like, shape (6,)
            Control-point poses (m, rad). A pose that is not finite leaves
            what it would move where it was.
        strokes_m, forces_n : array_like, shape (6,)
            Actuator strokes (m) and forces (N), for the colours.
        mode : {"stroke", "force"}
            What the colours show.
        exaggeration : float
            Factor on the specimen's lateral deformation.
        """
        layout = self.layout
        v0 = layout.control_point_m
        measured, target = np.asarray(measured_pose, dtype=float), np.asarray(target_pose, dtype=float)
        if np.all(np.isfinite(target)):
            self.target.position, self.target.wxyz = platform_transform(target, v0)
        if np.all(np.isfinite(measured)):
            self.platform.position, self.platform.wxyz = platform_transform(measured, v0)
            self._place_actuators(platform_points(measured, v0, layout.geometry.platform_pins_m))
            self._place_specimen(measured, exaggeration)
        for j, fraction in enumerate(colours.usage(mode, layout.geometry, strokes_m, forces_n)):
            colour = colours.usage_colour(float(fraction))
            if colour != self._colours[j]:
                self.barrels[j].color = colour
                self._colours[j] = colour

    def update_from_status(self, snapshot: dict, mode: str, exaggeration: float) -> None:
        """:meth:`update` from a telemetry snapshot (``measured_displacement``,
        ``cartesian_target``, ``stroke``, ``force``)."""
        self.update(_row(snapshot, "measured_displacement"), _row(snapshot, "cartesian_target"),
                    _row(snapshot, "stroke"), _row(snapshot, "force"), mode, exaggeration)

    def _place_actuators(self, platform_pins_m: np.ndarray) -> None:
        for j, (base, pin) in enumerate(zip(self.layout.geometry.base_pins_m, platform_pins_m)):
            _, wxyz, length = member_pose(base, pin)
            axis = (pin - base) / length
            self.barrels[j].position = base + axis * (self._barrel_lengths[j] / 2)
            self.rods[j].position = pin - axis * (self._rod_lengths[j] / 2)
            self.barrels[j].wxyz = self.rods[j].wxyz = wxyz

    def _place_specimen(self, measured: np.ndarray, exaggeration: float) -> None:
        if not self.segments:
            return
        points = column_axis(measured, self.layout.control_point_m, self.layout.specimen_height_m, exaggeration)
        for segment, start, end in zip(self.segments, points[:-1], points[1:]):
            segment.position, segment.wxyz, _ = member_pose(start, end)
