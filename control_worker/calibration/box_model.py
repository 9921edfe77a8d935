"""A calibration's model of the box, as the controller would use it.

A worker's calibration is pending until an admin accepts it, so the runner
keeps its kinematics and LVDT corrections. To verify the result before that,
the plan commands strokes that the *updated* model says reach a pose, and
reads the instrument through the identified instrument frame:

- the geometry (pins, initial lengths) gives the strokes l_j(pose) − l0_j
  (Eq. 4.9);
- the LVDT gains g_j, relative to the readings the runner works in, make the
  reading that stroke gives (1 + g_j)·stroke: the command the runner must
  hold;
- the instrument frame (d_f, φ_f) maps an instrument reading (m_t, m_Ψ) to
  the box frame: t = R_fᵀ(m_t − d_f), Ψ = R_fᵀ·Ψ(m_Ψ), R_f = Ψ(φ_f) (the model
  of :mod:`control_worker.calibration.full`).

The geometry in use, no gains and the identity frame are the model "before".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control_worker.geometry import Geometry
from control_worker.kinematics import Kinematics, euler_angles, rotation_matrix


@dataclass(frozen=True)
class BoxModel:
    """Geometry, relative LVDT gains and instrument frame of one calibration state.

    Attributes
    ----------
    geometry : Geometry
    control_point_m : ndarray, shape (3,)
    lvdt_gains : ndarray, shape (6,)
        g_j relative to the runner's readings (0: the readings are true strokes).
    instrument_frame : ndarray, shape (6,)
        (d_f m, φ_f rad); zeros: the instrument measures in box axes.
    """

    geometry: Geometry
    control_point_m: np.ndarray
    lvdt_gains: np.ndarray = field(default_factory=lambda: np.zeros(6))
    instrument_frame: np.ndarray = field(default_factory=lambda: np.zeros(6))

    @property
    def kinematics(self) -> Kinematics:
        return Kinematics(self.geometry, self.control_point_m)

    def commands_for(self, poses) -> np.ndarray:
        """Runner strokes (readings, m) that put the box at box-frame ``poses`` (n, 6)."""
        return (1.0 + self.lvdt_gains) * self.kinematics.inverse_many(np.atleast_2d(poses))

    def to_box(self, instrument_pose) -> np.ndarray:
        """An instrument reading (m, rad) in box axes, shape (6,)."""
        reading = np.asarray(instrument_pose, dtype=float)
        frame = rotation_matrix(*self.instrument_frame[3:])
        translation = frame.T @ (reading[:3] - self.instrument_frame[:3])
        return np.concatenate((translation, euler_angles(frame.T @ rotation_matrix(*reading[3:]))))
