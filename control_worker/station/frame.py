"""A box's control point in the station's frame (its :class:`~control_worker.station.config.Placement`).

A box's pose ``[x, y, z, rx, ry, rz]`` is its control point's, in the box's own
frame (+z down toward the specimen, Ψ = Rz·Ry·Rx). Placed in the station by
the rotation ``R`` of its axes and the position ``p`` of its control point, a
box pose (t, Ψ) is the station pose (p + R·t, R·Ψ·Rᵀ): the platform's
orientation relative to its rest, seen along the station's axes. Small motions
and loads at the attachment point turn with ``T = diag(R, R)``: u_station =
T·u_box, loads_box = Tᵀ·loads_station (the moment is about the same point).
"""

from __future__ import annotations

import numpy as np

from control_worker.kinematics import euler_angles, rotation_matrix
from control_worker.station.config import Placement


class Frame:
    """The transforms between one box's frame and the station's."""

    def __init__(self, placement: Placement):
        self.rotation = rotation_matrix(*placement.rotation_rad)
        self.position = np.array(placement.position_m, dtype=float)
        self.transform = np.zeros((6, 6))
        self.transform[:3, :3] = self.transform[3:, 3:] = self.rotation

    def to_station(self, pose) -> np.ndarray:
        """A box pose as the station pose of its control point."""
        pose = np.asarray(pose, dtype=float)
        orientation = self.rotation @ rotation_matrix(*pose[3:]) @ self.rotation.T
        return np.concatenate([self.position + self.rotation @ pose[:3], euler_angles(orientation)])

    def to_box(self, pose) -> np.ndarray:
        """A station pose of this box's control point as the box's own pose."""
        pose = np.asarray(pose, dtype=float)
        orientation = self.rotation.T @ rotation_matrix(*pose[3:]) @ self.rotation
        return np.concatenate([self.rotation.T @ (pose[:3] - self.position), euler_angles(orientation)])

    def motion_to_station(self, u) -> np.ndarray:
        """A small motion (or a load) in the box's frame, in the station's axes."""
        return self.transform @ np.asarray(u, dtype=float)

    def motion_to_box(self, u) -> np.ndarray:
        """A small motion (or a load) in the station's axes, in the box's frame."""
        return self.transform.T @ np.asarray(u, dtype=float)
