"""The specimen drawn deformed: columns standing below the platforms' control points.

A box's own column stands below its platform (+z points down toward it): its
base is fixed at v0 + (0, 0, H) and its top follows the control point. A
station's cantilever is one column of two segments along the station's z
axis: the lower from its fixed base up to the middle box, the upper from there
to the top box. Along a segment of length L the lateral deflection is the cubic
Hermite curve through its two ends' displacements w and slopes w' (the slopes
the boxes' rotations give them; zero at a clamped base):
w(s) = h00·w₀ + h10·L·w₀' + h01·w₁ + h11·L·w₁', with h00 = 2s³ − 3s² + 1,
h10 = s³ − 2s² + s, h01 = 3s² − 2s³, h11 = s³ − s², s = 0 at the segment's
bottom, 1 at its top; a column clamped at its base with the measured
displacement Δ and rotation θ at its top is w(s) = Δ·(3s² − 2s³) + H·θ·(s³ − s²)
(double curvature when the platform does not rotate). Lateral displacements and
slopes are multiplied by an exaggeration factor so that millimetres show on a
column of a few hundred; the axial displacement is drawn true.
"""

from __future__ import annotations

import numpy as np

from control_worker.simulation.config import SpecimenModel
from control_worker.simulation.specimens import make_specimen

SEGMENTS = 8


def segment_length_m(kind: str, params: dict) -> float:
    """A pier model's length (m): its ``height`` (the RC pier) or its ``L``.

    Raises
    ------
    ValueError
        ``kind`` or ``params`` are not a pier model's.
    """
    model = make_specimen(kind, **params).params
    return float(getattr(model, "height", None) or model.L)


def specimen_height_m(specimen: SpecimenModel) -> float | None:
    """The specimen's height (m) from its kind and parameters; None for no specimen."""
    if specimen.kind == "none":
        return None
    return segment_length_m(specimen.kind, specimen.params)


def _lateral(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A small motion's lateral displacement (x, y) and the slopes dw/d(rise) its rotation
    gives a column's upward axis −z (Eq. 4.7 applied to it): x gets −θy, y gets +θx."""
    return u[:2], np.array((-u[4], u[3]))


def segment_axis(bottom_m, length_m: float, bottom_motion, top_motion, exaggeration: float,
                 segments: int = SEGMENTS) -> np.ndarray:
    """Points along a deformed segment's axis, bottom first, shape (segments + 1, 3), m.

    Parameters
    ----------
    bottom_m : array_like, shape (3,)
        The segment's bottom at rest, m; its top at rest is ``length_m`` above (toward −z).
    length_m : float
        L, the segment's length, m.
    bottom_motion, top_motion : array_like, shape (6,)
        The small motions ``[x, y, z, rx, ry, rz]`` (m, rad) of its two ends, in the
        drawing's axes (zero: a clamped end).
    exaggeration : float
        Factor on the lateral displacements and slopes (1: true scale).
    """
    bottom, u0, u1 = (np.asarray(v, dtype=float) for v in (bottom_m, bottom_motion, top_motion))
    s = np.linspace(0.0, 1.0, segments + 1)[:, None]
    (w0, slope0), (w1, slope1) = _lateral(u0), _lateral(u1)
    h00, h10, h01, h11 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s, 3 * s ** 2 - 2 * s ** 3, s ** 3 - s ** 2
    lateral = exaggeration * (h00 * w0 + h10 * length_m * slope0 + h01 * w1 + h11 * length_m * slope1)
    z0, z1 = bottom[2] + u0[2], bottom[2] - length_m + u1[2]
    return np.column_stack((bottom[:2] + lateral, z0 + s[:, 0] * (z1 - z0)))


def column_axis(pose, control_point_m, height_m: float, exaggeration: float,
                segments: int = SEGMENTS) -> np.ndarray:
    """Points along a box's own deformed column, base first, shape (segments + 1, 3), m.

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
    base = np.asarray(control_point_m, dtype=float) + (0.0, 0.0, height_m)
    return segment_axis(base, height_m, np.zeros(6), pose, exaggeration, segments)


def cantilever_axis(base_m, lower_m: float, upper_m: float, middle_motion, top_motion, exaggeration: float,
                    segments: int = SEGMENTS) -> tuple[np.ndarray, np.ndarray]:
    """The station's cantilever deformed: the lower segment's points (base to middle) and
    the upper's (middle to top), each shape (segments + 1, 3), m, station frame.

    Parameters
    ----------
    base_m : array_like, shape (3,)
        The clamped base, m: ``lower_m`` below the middle box's attachment (toward +z).
    lower_m, upper_m : float
        The segments' lengths, m.
    middle_motion, top_motion : array_like, shape (6,)
        The middle and top boxes' measured motions in the station's axes (m, rad).
    exaggeration : float
        Factor on the lateral displacements and slopes.
    """
    base = np.asarray(base_m, dtype=float)
    lower = segment_axis(base, lower_m, np.zeros(6), middle_motion, exaggeration, segments)
    upper = segment_axis(base - (0.0, 0.0, lower_m), upper_m, middle_motion, top_motion, exaggeration, segments)
    return lower, upper
