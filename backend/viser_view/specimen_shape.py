"""The specimen drawn deformed: a column from its fixed base up to the platform's control point.

The column stands below the platform (+z points down toward it): its base is
fixed at v0 + (0, 0, H) and its top follows the control point. The lateral
deflection along the column is the cubic Hermite curve of a member whose base
is clamped (zero slope) and whose top has the measured displacement Δ and the
slope the platform's rotation gives it (double curvature when the platform
does not rotate): w(s) = Δ·(3s² − 2s³) + H·θ·(s³ − s²), s = 0 at the base, 1 at
the top. Lateral displacements and slopes are multiplied by an exaggeration
factor so that millimetres show on a column of a few hundred; the axial
displacement is drawn true.
"""

from __future__ import annotations

import numpy as np

from control_worker.simulation.config import SpecimenModel
from control_worker.simulation.specimens import make_specimen

SEGMENTS = 8


def specimen_height_m(specimen: SpecimenModel) -> float | None:
    """The specimen's height (m) from its kind and parameters; None for no specimen."""
    if specimen.kind == "none":
        return None
    params = make_specimen(specimen.kind, **specimen.params).params
    return float(getattr(params, "height", None) or params.L)


def column_axis(pose, control_point_m, height_m: float, exaggeration: float,
                segments: int = SEGMENTS) -> np.ndarray:
    """Points along the deformed column's axis, base first, shape (segments + 1, 3), m.

    Parameters
    ----------
    pose : array_like, shape (6,)
        The control point's ``[x, y, z, rx, ry, rz]`` (m, rad), zero where the
        specimen is unloaded.
    control_point_m : array_like, shape (3,)
        v0 relative to the platform centre, m: the column's top at zero pose.
    height_m : float
        H, the column's height, m.
    exaggeration : float
        Factor on the lateral displacements and slopes (1: true scale).
    """
    u = np.asarray(pose, dtype=float)
    top = np.asarray(control_point_m, dtype=float)
    base = top + (0.0, 0.0, height_m)
    s = np.linspace(0.0, 1.0, segments + 1)
    rise = s * (height_m - u[2])                       # up the column, toward −z
    # Slopes dw/d(rise) of the top from the platform's rotation (Eq. 4.7 applied
    # to the column's upward axis −z): x gets −θy, y gets +θx.
    slope_x, slope_y = -u[4], u[3]
    h01, h11 = 3 * s ** 2 - 2 * s ** 3, s ** 3 - s ** 2
    lateral_x = exaggeration * (u[0] * h01 + height_m * slope_x * h11)
    lateral_y = exaggeration * (u[1] * h01 + height_m * slope_y * h11)
    return np.column_stack((base[0] + lateral_x, base[1] + lateral_y, base[2] - rise))
