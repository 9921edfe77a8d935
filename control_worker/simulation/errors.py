"""Errors of a real box that the six-length calibration does not model.

The report's calibration (§4.3-4.4) assumes the pins are where the drawings put
them, the LVDTs read the true stroke and the external instrument measures in
box axes; only the six initial lengths are wrong. A real box also has

- pin-position errors: every coordinate of every base and platform pin off by
  a Gaussian error of σ ``pin_sigma_m``. The box frame is the one in which the
  base pins fit their drawing best, so the base pins' errors have their rigid-
  motion part removed (``control_worker.rigid_motion``): a rigid motion of all
  base pins is a change of frame, not an error of the box;
- LVDT gain errors: a channel reads (1 + g_j)·stroke, g_j of σ ``lvdt_gain_sigma``;
- a rigid misalignment of the external instrument: it reports a pose (t, Ψ) of
  the platform as (R_f·t + d_f, R_f·Ψ), R_f = Ψ(φ_f) with φ_f and d_f of σ
  ``frame_sigma_rad`` and ``frame_sigma_m`` (the instrument's axes are the box
  axes moved by that rigid motion);
- a constant bias of the external readings on top of their noise: σ
  ``external_bias_m`` on x, y, z and σ √2·bias/arm on the rotations, as the noise.

They are drawn once from ``seed`` (:func:`draw_errors`), so a run reproduces.
With every σ zero (the default) nothing changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_worker.geometry import Geometry
from control_worker.kinematics import euler_angles, rotation_matrix
from control_worker.rigid_motion import without_rigid_motion
from control_worker.simulation.config import KinematicErrorModel, SensorModel


@dataclass(frozen=True)
class KinematicErrors:
    """One draw of the unmodelled errors (SI).

    Attributes
    ----------
    base_pins_m, platform_pins_m : ndarray, shape (6, 3)
        True pin position − nominal, m.
    lvdt_gains : ndarray, shape (6,)
        g_j: LVDT reading = (1 + g_j)·true stroke.
    frame : ndarray, shape (6,)
        Instrument frame (d_f, φ_f): m and rad (Ψ angles).
    bias : ndarray, shape (6,)
        Constant offset of every external reading, m and rad.
    """

    base_pins_m: np.ndarray
    platform_pins_m: np.ndarray
    lvdt_gains: np.ndarray
    frame: np.ndarray
    bias: np.ndarray

    def true_geometry(self, nominal: Geometry, length_errors_m) -> Geometry:
        """The box as built: perturbed pins, initial lengths nominal l0 + ``length_errors_m``."""
        return Geometry(nominal.name, nominal.base_pins_m + self.base_pins_m,
                        nominal.platform_pins_m + self.platform_pins_m, nominal.stroke_limit_m,
                        nominal.force_capacity_n, nominal.initial_lengths_m + np.asarray(length_errors_m))

    def to_instrument(self, pose) -> np.ndarray:
        """A box-frame pose as the misaligned instrument reports it (before noise and bias)."""
        pose = np.asarray(pose, dtype=float)
        rotation = rotation_matrix(*self.frame[3:])
        return np.concatenate((rotation @ pose[:3] + self.frame[:3],
                               euler_angles(rotation @ rotation_matrix(*pose[3:]))))


def draw_errors(model: KinematicErrorModel, sensors: SensorModel, nominal: Geometry) -> KinematicErrors:
    """Draw every error of the box ``nominal`` from ``model.seed`` (the same seed, the same box)."""
    rng = np.random.default_rng(model.seed)
    rotation_bias = math.sqrt(2.0) * model.external_bias_m / sensors.external_arm_m
    return KinematicErrors(
        base_pins_m=without_rigid_motion(rng.normal(0.0, 1.0, (6, 3)) * model.pin_sigma_m,
                                         nominal.base_pins_m),
        platform_pins_m=rng.normal(0.0, 1.0, (6, 3)) * model.pin_sigma_m,
        lvdt_gains=rng.normal(0.0, 1.0, 6) * model.lvdt_gain_sigma,
        frame=rng.normal(0.0, 1.0, 6) * np.array([model.frame_sigma_m] * 3 + [model.frame_sigma_rad] * 3),
        bias=rng.normal(0.0, 1.0, 6) * np.array([model.external_bias_m] * 3 + [rotation_bias] * 3))
