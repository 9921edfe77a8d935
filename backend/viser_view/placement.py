"""Where the scene's rigid parts sit: the platform frame at a pose, a member between two points.

Positions are in the box frame (m, +z down toward the specimen), orientations
unit quaternions ``(w, x, y, z)`` as viser takes them.
"""

from __future__ import annotations

import numpy as np
from viser import transforms

from control_worker.kinematics import as_pose, rotation_matrix

_Z = np.array((0.0, 0.0, 1.0))


def platform_transform(pose, control_point_m) -> tuple[np.ndarray, np.ndarray]:
    """The platform's frame for a control-point pose.

    A platform point p (relative to the platform centre at zero stroke) is at
    v0 + d + Ψ·(p − v0) (Eq. 4.8), so the frame is the rotation Ψ (Eq. 4.7)
    with the translation v0 + d − Ψ·v0.

    Parameters
    ----------
    pose : array_like, shape (6,)
        ``[x, y, z, rx, ry, rz]`` of the control point (m, rad).
    control_point_m : array_like, shape (3,)
        v0, the control point relative to the platform centre, m.

    Returns
    -------
    position : ndarray, shape (3,)
        The frame's origin, m.
    wxyz : ndarray, shape (4,)
        Ψ as a unit quaternion.
    """
    u = as_pose(pose)
    v0 = np.asarray(control_point_m, dtype=float)
    psi = rotation_matrix(*u[3:])
    return v0 + u[:3] - psi @ v0, transforms.SO3.from_matrix(psi).wxyz


def platform_points(pose, control_point_m, points_m) -> np.ndarray:
    """Platform points (N, 3), given at zero stroke, moved to ``pose`` (Eq. 4.8), m."""
    position, wxyz = platform_transform(pose, control_point_m)
    return np.asarray(points_m, dtype=float) @ transforms.SO3(wxyz).as_matrix().T + position


def member_pose(start_m, end_m) -> tuple[np.ndarray, np.ndarray, float]:
    """A member (a cylinder along its local z) from ``start_m`` to ``end_m``.

    Returns
    -------
    midpoint : ndarray, shape (3,)
        Where the member's centre goes, m.
    wxyz : ndarray, shape (4,)
        The rotation taking local +z onto the direction start → end.
    length : float
        |end − start|, m.
    """
    start, end = np.asarray(start_m, dtype=float), np.asarray(end_m, dtype=float)
    axis = end - start
    length = float(np.linalg.norm(axis))
    if length == 0.0:
        raise ValueError("a member's two ends coincide")
    return (start + end) / 2, direction_quaternion(axis / length), length


def direction_quaternion(direction) -> np.ndarray:
    """The shortest rotation taking +z onto the unit vector ``direction``, as ``(w, x, y, z)``."""
    d = np.asarray(direction, dtype=float)
    cos_angle = float(np.dot(_Z, d))
    if cos_angle < -1.0 + 1e-12:                       # straight down -z: half a turn about x
        return np.array((0.0, 1.0, 0.0, 0.0))
    q = np.concatenate(((1.0 + cos_angle,), np.cross(_Z, d)))
    return q / np.linalg.norm(q)
