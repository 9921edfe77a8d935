"""Exact LBCB kinematics: Cartesian pose <-> actuator lengths, and loads.

A pose is ``u = [x, y, z, θx, θy, θz]``: the translation d of the control point
(m) and roll-pitch-yaw angles (rad) with Ψ = Rz(θz)·Ry(θy)·Rx(θx) (Eq. 4.7, with
the standard Ry). Platform pins move as p_j = v0 + d + Ψ r0j (Eq. 4.8), so

    l_j = |d − (I − Ψ) r0j + p0j − q0j|                                (Eq. 4.9)

which is closed form. The reverse, u = Ω(l) (Eq. 4.11), is solved by
Newton-Raphson with the analytic kinematic Jacobian J_k = ∂l/∂u (Eq. A.4).

Loads are physical forces (N) and moments about the control point (N·m) in the
box frame: with unit actuator axes n_j and arms r_j = Ψ r0j,
F = Σ f_j n_j and M = Σ f_j (r_j × n_j). Their virtual work with the
translation and the angular rotation ω equals Σ f_j δl_j (ω = E(θ)·δθ, with E
the Euler-rate matrix below; E = I at θ = 0, so near zero this is J_kᵀ f).
"""

from __future__ import annotations

import math

import numpy as np

from control_worker.geometry import Geometry
from control_worker.kinematics_core import SINGULAR, core_class


class KinematicsError(RuntimeError):
    """Forward kinematics failed; no pose is returned rather than a wrong one."""


def rotation_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """Ψ = Rz(θz)·Ry(θy)·Rx(θx), Eq. (4.7) with the standard Ry."""
    cx, sx = math.cos(rx), math.sin(rx)
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    return np.array((
        (cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx),
        (sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx),
        (-sy, cy * sx, cy * cx),
    ))


def rotation_matrices(angles: np.ndarray) -> np.ndarray:
    """Vectorised Eq. (4.7): angles (N, 3) -> Ψ (N, 3, 3)."""
    c, s = np.cos(angles), np.sin(angles)
    cx, cy, cz = c[:, 0], c[:, 1], c[:, 2]
    sx, sy, sz = s[:, 0], s[:, 1], s[:, 2]
    out = np.empty((len(angles), 3, 3))
    out[:, 0, 0] = cz * cy
    out[:, 0, 1] = cz * sy * sx - sz * cx
    out[:, 0, 2] = cz * sy * cx + sz * sx
    out[:, 1, 0] = sz * cy
    out[:, 1, 1] = sz * sy * sx + cz * cx
    out[:, 1, 2] = sz * sy * cx - cz * sx
    out[:, 2, 0] = -sy
    out[:, 2, 1] = cy * sx
    out[:, 2, 2] = cy * cx
    return out


def euler_angles(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_matrix` for |θy| < 90°."""
    ry = math.asin(max(-1.0, min(1.0, -rotation[2, 0])))
    rx = math.atan2(rotation[2, 1], rotation[2, 2])
    rz = math.atan2(rotation[1, 0], rotation[0, 0])
    return rx, ry, rz


def euler_rate_matrix(rx: float, ry: float, rz: float) -> np.ndarray:
    """E(θ) with ω = E·θ̇ for Ψ = Rz·Ry·Rx: columns Rz·Ry·ex, Rz·ey, ez."""
    cy, sy = math.cos(ry), math.sin(ry)
    cz, sz = math.cos(rz), math.sin(rz)
    return np.array(((cz * cy, -sz, 0.0), (sz * cy, cz, 0.0), (-sy, 0.0, 1.0)))


def as_pose(value, name: str = "pose") -> np.ndarray:
    """Validate a 6-vector (finite floats) and return it as a new array."""
    try:
        out = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be six numbers, got {value!r}") from None
    if out.shape != (6,):
        raise ValueError(f"{name} must have 6 values, got shape {out.shape}")
    # One reduction instead of isfinite().all(): NaN and ±Inf both poison the sum.
    if not math.isfinite(out.sum()) and not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains NaN or Inf: {out.tolist()}")
    return out


def _six_floats(value, name: str) -> list[float]:
    """:func:`as_pose` as a list of floats, with a fast path for a list (DAQ readings)."""
    if type(value) is list and len(value) == 6:
        try:
            out = [float(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be six numbers, got {value!r}") from None
        if math.isfinite(sum(out)) or all(map(math.isfinite, out)):
            return out
    return as_pose(value, name).tolist()


class Kinematics:
    """Transform between Cartesian control-point space and actuator space.

    Parameters
    ----------
    geometry : Geometry
        Pins and initial lengths l0 (Eq. 4.3 or a calibration).
    control_point_m : array_like, shape (3,)
        v0, the control point relative to the platform centre, m (§5.4.2).
    alignment : array_like, shape (3, 3), optional
        Rotation A from the user's axes to the box axes (v_box = A·v_user),
        for a specimen or a lab frame not aligned with the box. Poses and loads
        given to and returned by this object are in the user's axes.
    """

    def __init__(self, geometry: Geometry, control_point_m=(0.0, 0.0, 0.0), alignment=None):
        self.geometry = geometry
        v0 = np.array(control_point_m, dtype=float)
        if v0.shape != (3,) or not np.all(np.isfinite(v0)):
            raise ValueError(f"control point must be three finite numbers, got {control_point_m!r}")
        self.control_point_m = v0
        self._alignment = None
        if alignment is not None:
            a = np.array(alignment, dtype=float)
            if a.shape != (3, 3) or not np.allclose(a @ a.T, np.eye(3), atol=1e-9) \
                    or np.linalg.det(a) < 0:
                raise ValueError("alignment must be a proper 3x3 rotation matrix")
            if not np.allclose(a, np.eye(3), atol=0):
                self._alignment = a
        self._r0 = geometry.platform_pins_m - v0                                   # Eq. (4.5)
        self._offset = v0 - geometry.base_pins_m                                   # v0 − q0j
        self.l0 = np.array(geometry.initial_lengths_m)
        self._l0_list = self.l0.tolist()
        pins = [tuple(a) + tuple(o) for a, o in zip(self._r0.tolist(), self._offset.tolist())]
        self._core = core_class()(pins, self._l0_list)     # the per-tick half, see kinematics_core

    @property
    def last_iterations(self) -> int:
        """Newton iterations the last :meth:`forward` took (0: the strokes had not changed)."""
        return self._core.last_iterations

    # ---- frames -------------------------------------------------------------
    def _to_box(self, pose: np.ndarray) -> np.ndarray:
        if self._alignment is None:
            return pose
        a = self._alignment
        rot = a @ rotation_matrix(*pose[3:]) @ a.T
        return np.concatenate((a @ pose[:3], euler_angles(rot)))

    def _to_user(self, pose: np.ndarray) -> np.ndarray:
        if self._alignment is None:
            return pose
        a = self._alignment
        rot = a.T @ rotation_matrix(*pose[3:]) @ a
        return np.concatenate((a.T @ pose[:3], euler_angles(rot)))

    def _box_list(self, pose: list[float]) -> list[float]:
        return pose if self._alignment is None else self._to_box(np.array(pose)).tolist()

    # ---- Cartesian -> actuator ------------------------------------------------
    def lengths(self, pose) -> np.ndarray:
        """Actuator lengths l (m) for a pose, closed form (Eq. 4.9)."""
        return np.array(self._core.lengths(self._box_list(_six_floats(pose, "pose"))))

    def inverse(self, pose) -> np.ndarray:
        """Actuator strokes δl = l − l0 (m) for a pose (Eqs. 4.9, 4.12)."""
        return self.lengths(pose) - self.l0

    def inverse_many(self, poses) -> np.ndarray:
        """Vectorised :meth:`inverse`: poses (N, 6) -> strokes (N, 6)."""
        poses = np.array(poses, dtype=float)
        if poses.ndim != 2 or poses.shape[1] != 6:
            raise ValueError(f"poses must have shape (N, 6), got {poses.shape}")
        if not np.all(np.isfinite(poses)):
            raise ValueError("poses contain NaN or Inf")
        if self._alignment is not None:
            poses = np.array([self._to_box(p) for p in poses])
        rots = rotation_matrices(poses[:, 3:])
        vec = np.einsum("nab,jb->nja", rots, self._r0) + self._offset + poses[:, None, :3]
        return np.sqrt(np.einsum("nja,nja->nj", vec, vec)) - self.l0

    # ---- Jacobian -------------------------------------------------------------
    def jacobian(self, pose) -> np.ndarray:
        """Kinematic Jacobian J_k = ∂l/∂u (Eq. A.4), shape (6, 6), in user axes."""
        user = as_pose(pose)
        box = self._to_box(user)
        jac = self._box_jacobian(box)
        if self._alignment is None:
            return jac
        # Chain rule through the frame change, by central differences of the
        # (smooth, exact) pose map; alignment is a set-up option, not a hot path.
        step = 1e-7
        dbox = np.empty((6, 6))
        for k in range(6):
            e = np.zeros(6)
            e[k] = step
            dbox[:, k] = (self._to_box(user + e) - self._to_box(user - e)) / (2 * step)
        return jac @ dbox

    def _box_jacobian(self, box: np.ndarray) -> np.ndarray:
        return np.array(self._core.jacobian_rows(box.tolist()))

    # ---- actuator -> Cartesian --------------------------------------------------
    def forward(self, strokes, guess=None) -> np.ndarray:
        """Pose for measured strokes: modified Newton-Raphson with J_k (App. A, Fig. A.1).

        Warm-started from ``guess`` or the last solved pose. J_k⁻¹ is re-used
        while the pose stays within ``JACOBIAN_REFRESH`` of where it was
        evaluated and the residual contracts at least tenfold per iteration.
        Converges until every length residual is ≤ 1e-12 m, or raises
        :class:`KinematicsError` (never a wrong pose).
        """
        strokes = _six_floats(strokes, "strokes")
        box_guess = None if guess is None else self._to_box(as_pose(guess, "guess")).tolist()
        pose = self._core.forward(strokes, box_guess)
        if pose is None:
            raise self._failure(strokes)
        return self._to_user(np.array(pose))

    def tick_pose(self, strokes) -> list[float]:
        """:meth:`forward` from the last pose, as a list of floats: the servo
        tick's measured pose (the same solution, without the array)."""
        strokes = _six_floats(strokes, "strokes")
        pose = self._core.forward(strokes, None)
        if pose is None:
            raise self._failure(strokes)
        return pose if self._alignment is None else self._to_user(np.array(pose)).tolist()

    def _failure(self, strokes) -> KinematicsError:
        if self._core.failure == SINGULAR:
            return KinematicsError("kinematic Jacobian is singular at the current pose")
        return KinematicsError(
            f"forward kinematics did not converge for strokes {list(strokes)} "
            f"(residual {self._core.last_residual:.3e} m); the strokes may be outside the box's "
            "reachable space")

    def tick_loads(self, forces_n) -> list[float]:
        """Loads [Fx..Mz] at the last :meth:`forward` pose, as floats: the same
        transform as :meth:`loads_to_cartesian`, with J_k evaluated at that pose."""
        loads = self._core.tick_loads(forces_n)
        if loads is None:
            raise self._failure(forces_n)
        if self._alignment is None:
            return loads
        return self._rotate_loads(np.array(loads), to_box=False).tolist()

    # ---- the plant's view: a pose that follows continuously moving strokes -----------
    def follow(self, strokes_m) -> list[float]:
        """Box-frame pose for strokes that moved a little since the last call
        (one Newton step per call, see ``ScalarCore.follow``); also leaves
        J_k⁻¹ for :meth:`follow_forces`. Trusted input (the plant)."""
        pose = self._core.follow(strokes_m)
        if pose is None:
            raise self._failure(strokes_m)
        return pose

    def follow_forces(self, loads) -> list[float]:
        """Actuator forces carrying box-frame ``loads`` at the last :meth:`follow` pose:
        f = J_k⁻ᵀ·[F; Eᵀ M] (the statics of Eq. A.4)."""
        return self._core.follow_forces(loads)

    def forward_many(self, strokes) -> np.ndarray:
        """Poses for many stroke sets (N, 6), each warm-started from the previous."""
        strokes = np.array(strokes, dtype=float)
        if strokes.ndim != 2 or strokes.shape[1] != 6:
            raise ValueError(f"strokes must have shape (N, 6), got {strokes.shape}")
        return np.array([self.forward(s) for s in strokes])

    # ---- loads -------------------------------------------------------------------
    # With J_k = [n, (r×n)ᵀE] the physical loads are F = Σ f n and
    # M = Σ f (r × n) = E⁻ᵀ·(J_kᵀ f)[3:], so no second matrix is built.
    def loads_to_cartesian(self, forces_n, pose) -> np.ndarray:
        """Actuator forces (N, + pushing the platform) -> [Fx, Fy, Fz, Mx, My, Mz] (N, N·m)."""
        forces = as_pose(forces_n, "forces")
        box = self._to_box(as_pose(pose))
        generalized = self._box_jacobian(box).T @ forces
        e = euler_rate_matrix(box[3], box[4], box[5])
        loads = np.concatenate((generalized[:3], np.linalg.solve(e.T, generalized[3:])))
        return self._rotate_loads(loads, to_box=False)

    def loads_to_actuators(self, loads, pose) -> np.ndarray:
        """Cartesian loads at the control point (N, N·m) -> actuator forces (N)."""
        box_loads = self._rotate_loads(as_pose(loads, "loads"), to_box=True)
        box = self._to_box(as_pose(pose))
        e = euler_rate_matrix(box[3], box[4], box[5])
        generalized = np.concatenate((box_loads[:3], e.T @ box_loads[3:]))
        try:
            return np.linalg.solve(self._box_jacobian(box).T, generalized)
        except np.linalg.LinAlgError:
            raise KinematicsError("kinematic Jacobian is singular at the current pose") from None

    def _rotate_loads(self, loads: np.ndarray, to_box: bool) -> np.ndarray:
        if self._alignment is None:
            return loads
        a = self._alignment if to_box else self._alignment.T
        return np.concatenate((a @ loads[:3], a @ loads[3:]))
