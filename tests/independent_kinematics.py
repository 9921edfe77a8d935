"""An LBCB kinematics written from the geometry alone, to check the controller's.

Nothing here comes from ``control_worker.kinematics`` or ``kinematics_core``:
the rotation is scipy's (intrinsic z-y'-x'' Euler angles, i.e. Ψ = Rz·Ry·Rx as
DESIGN §4 and Eq. 4.7 with the standard Ry define it), the leg lengths are the
distances between the moved platform pins and the base pins (Eq. 4.8's pin
motion, written out), the forward solution is a plain Newton iteration on
those six distances with a finite-difference Jacobian, and the statics are the
force and moment balance of the six leg forces along the legs.

Poses are ``[x, y, z, θx, θy, θz]`` of the control point (m, rad), strokes
are lengths minus the initial lengths (m), loads are the force (N) and the
moment about the control point (N·m) in the box frame.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Forward: stop when every length residual is this small (m); a few ulps of a 0.3-2 m leg.
LENGTH_RESIDUAL_M = 1e-13
MAX_NEWTON_ITERATIONS = 50
# Central-difference step of the length Jacobian (m and rad): truncation ~h², round-off ~eps/h.
DIFFERENCE_STEP = 1e-6


class IndependentSolverError(RuntimeError):
    """The Newton iteration did not reach the length residual."""


def rotation(angles_rad) -> np.ndarray:
    """Ψ = Rz(θz)·Ry(θy)·Rx(θx) for ``angles_rad = (θx, θy, θz)``, by scipy."""
    rx, ry, rz = angles_rad
    return Rotation.from_euler("ZYX", [rz, ry, rx]).as_matrix()


class IndependentKinematics:
    """Leg lengths, forward solution and statics of one box, from its pins.

    Parameters
    ----------
    geometry : control_worker.geometry.Geometry
        Only its data are read: base and platform pins (m, relative to the
        platform centre at zero stroke) and initial lengths (m).
    control_point_m : sequence of 3 floats
        The control point relative to the platform centre, m.
    """

    def __init__(self, geometry, control_point_m=(0.0, 0.0, 0.0)):
        self.base_pins_m = np.array(geometry.base_pins_m, dtype=float)
        self.platform_pins_m = np.array(geometry.platform_pins_m, dtype=float)
        self.initial_lengths_m = np.array(geometry.initial_lengths_m, dtype=float)
        self.control_point_m = np.array(control_point_m, dtype=float)
        self._pose = np.zeros(6)
        self._jacobian: np.ndarray | None = None     # ∂l/∂u where it was last evaluated

    # ---- pose -> legs ------------------------------------------------------------
    def moved_platform_pins(self, pose) -> np.ndarray:
        """Platform pins (6, 3) when the control point is at ``pose``: v0 + d + Ψ·(p0 − v0)."""
        pose = np.asarray(pose, dtype=float)
        arms = (self.platform_pins_m - self.control_point_m) @ rotation(pose[3:]).T
        return self.control_point_m + pose[:3] + arms

    def lengths(self, pose) -> np.ndarray:
        """The six pin-to-pin distances (m) at ``pose``."""
        return np.linalg.norm(self.moved_platform_pins(pose) - self.base_pins_m, axis=1)

    def strokes(self, pose) -> np.ndarray:
        """Lengths minus the initial lengths (m) at ``pose``."""
        return self.lengths(pose) - self.initial_lengths_m

    def jacobian(self, pose) -> np.ndarray:
        """∂l/∂u (6, 6) by central differences of :meth:`lengths`."""
        pose = np.asarray(pose, dtype=float)
        columns = []
        for k in range(6):
            step = np.zeros(6)
            step[k] = DIFFERENCE_STEP
            columns.append((self.lengths(pose + step) - self.lengths(pose - step)) / (2 * DIFFERENCE_STEP))
        return np.column_stack(columns)

    # ---- legs -> pose ------------------------------------------------------------
    def forward(self, strokes_m, guess=None) -> np.ndarray:
        """The pose whose strokes are ``strokes_m``: Newton from ``guess`` (or the last pose).

        The length Jacobian is kept from the last call while each iteration
        shrinks the residual at least tenfold, and re-evaluated otherwise.

        Raises
        ------
        IndependentSolverError
            If the residual does not fall below ``LENGTH_RESIDUAL_M``.
        """
        target = np.asarray(strokes_m, dtype=float) + self.initial_lengths_m
        pose = self._pose.copy() if guess is None else np.array(guess, dtype=float)
        residual = target - self.lengths(pose)
        for _ in range(MAX_NEWTON_ITERATIONS):
            if np.max(np.abs(residual)) <= LENGTH_RESIDUAL_M:
                self._pose = pose
                return pose.copy()
            if self._jacobian is None:
                self._jacobian = self.jacobian(pose)
            pose = pose + np.linalg.solve(self._jacobian, residual)
            previous, residual = residual, target - self.lengths(pose)
            if np.max(np.abs(residual)) > 0.1 * np.max(np.abs(previous)):
                self._jacobian = None
        raise IndependentSolverError(f"no pose for strokes {list(strokes_m)}: residual "
                                     f"{np.max(np.abs(residual)):.3e} m")

    # ---- statics -----------------------------------------------------------------
    def load_matrix(self, pose) -> np.ndarray:
        """Columns [n_j; r_j × n_j]: leg j's unit push on the platform and its moment arm
        about the control point, so that loads = load_matrix · leg forces."""
        pins = self.moved_platform_pins(pose)
        axes = pins - self.base_pins_m
        axes /= np.linalg.norm(axes, axis=1)[:, None]
        arms = pins - (self.control_point_m + np.asarray(pose, dtype=float)[:3])
        return np.vstack((axes.T, np.cross(arms, axes).T))

    def loads_to_actuators(self, loads, pose) -> np.ndarray:
        """Leg forces (N, + pushing the platform) in equilibrium with ``loads`` at ``pose``."""
        return np.linalg.solve(self.load_matrix(pose), np.asarray(loads, dtype=float))

    def loads_to_cartesian(self, forces_n, pose) -> np.ndarray:
        """Force and moment about the control point (N, N·m) of leg forces ``forces_n``."""
        return self.load_matrix(pose) @ np.asarray(forces_n, dtype=float)


class IndependentPlantKinematics(IndependentKinematics):
    """:class:`IndependentKinematics` with the calls the simulated box makes every tick.

    ``SimulatedBox(plant_kinematics=IndependentPlantKinematics)`` then moves its
    platform and carries its specimen with this solver instead of the controller's.
    """

    def follow(self, strokes_m) -> list[float]:
        """The pose for strokes that moved a little since the last call (a full Newton solve)."""
        return self.forward(strokes_m).tolist()

    def follow_forces(self, loads) -> list[float]:
        """Leg forces carrying ``loads`` at the last :meth:`follow` pose (N)."""
        return self.loads_to_actuators(loads, self._pose).tolist()
