"""Small rigid motions of a set of points, linearised.

A rigid motion (d, ω) moves point x_j by d + ω × x_j. Stacked over n points
that is a (3n, 6) matrix; its range is what a calibration cannot tell apart
from a change of reference frame, and the simulated box defines its frame so
that the base pins' errors have no component in it.
"""

from __future__ import annotations

import numpy as np


def rigid_motion_basis(points_m) -> np.ndarray:
    """Orthonormal basis of the small rigid motions of ``points_m`` (n, 3), shape (3n, 6).

    Row 3j + a is coordinate a of point j; columns span d (3) and ω × x_j (3).
    """
    points = np.asarray(points_m, dtype=float)
    blocks = []
    for x in points:
        cross = np.array(((0.0, x[2], -x[1]), (-x[2], 0.0, x[0]), (x[1], -x[0], 0.0)))  # ω ↦ ω × x
        blocks.append(np.hstack((np.eye(3), cross)))
    basis, _ = np.linalg.qr(np.vstack(blocks))
    return basis


def without_rigid_motion(errors_m, points_m) -> np.ndarray:
    """``errors_m`` (n, 3) minus their least-squares rigid-motion part at ``points_m``."""
    basis = rigid_motion_basis(points_m)
    flat = np.asarray(errors_m, dtype=float).reshape(-1)
    return (flat - basis @ (basis.T @ flat)).reshape(-1, 3)
