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
import operator

import numpy as np

from control_worker.geometry import Geometry

LENGTH_TOLERANCE_M = 1e-12
MAX_ITERATIONS = 25
_MAX_STEP = 0.5  # largest Newton correction accepted per iteration, m or rad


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
    if not math.isfinite(out.sum()):
        raise ValueError(f"{name} contains NaN or Inf: {out.tolist()}")
    return out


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
        self._pins = tuple(tuple(a) + tuple(o) for a, o in
                           zip(self._r0.tolist(), self._offset.tolist()))
        self._psi: tuple = ()
        self._jinv: tuple | None = None
        self._last_pose = [0.0] * 6
        self.last_iterations = 0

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

    # ---- Cartesian -> actuator ------------------------------------------------
    def _vectors(self, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Box-frame pose -> (a_j = p_j − q0j, l_j, Ψ r0j)."""
        arms = self._r0 @ rotation_matrix(pose[3], pose[4], pose[5]).T
        vec = arms + self._offset + pose[:3]
        return vec, np.sqrt(np.einsum("ij,ij->i", vec, vec)), arms

    def lengths(self, pose) -> np.ndarray:
        """Actuator lengths l (m) for a pose, closed form (Eq. 4.9)."""
        return self._vectors(self._to_box(as_pose(pose)))[1]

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
    def _jacobian_box(self, pose, vec, lengths, arms) -> np.ndarray:
        normals = vec / lengths[:, None]
        moment_arms = np.cross(arms, normals)
        jac = np.empty((6, 6))
        jac[:, :3] = normals
        jac[:, 3:] = moment_arms @ euler_rate_matrix(pose[3], pose[4], pose[5])
        return jac

    def jacobian(self, pose) -> np.ndarray:
        """Kinematic Jacobian J_k = ∂l/∂u (Eq. A.4), shape (6, 6), in user axes.

        Row j is [n_j, (r_j × n_j)ᵀ·E(θ)], the derivative of Eq. (4.9).
        """
        user = as_pose(pose)
        box = self._to_box(user)
        jac = self._jacobian_box(box, *self._vectors(box))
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

    # ---- actuator -> Cartesian --------------------------------------------------
    # The solver runs on plain floats: for six 3-vectors that is ~3x faster than
    # numpy here, and it is called every servo tick.
    def _lengths_scalar(self, pose) -> list[float]:
        """Eq. (4.9) on floats; also leaves Ψ in ``self._psi`` for the Jacobian."""
        x, y, z, rx, ry, rz = pose
        cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
        cz, sz = math.cos(rz), math.sin(rz)
        r00, r01, r02 = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
        r10, r11, r12 = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
        r20, r21, r22 = -sy, cy * sx, cy * cx
        self._psi = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        out = []
        for a0, a1, a2, o0, o1, o2 in self._pins:
            v0 = r00 * a0 + r01 * a1 + r02 * a2 + o0 + x
            v1 = r10 * a0 + r11 * a1 + r12 * a2 + o1 + y
            v2 = r20 * a0 + r21 * a1 + r22 * a2 + o2 + z
            out.append(math.sqrt(v0 * v0 + v1 * v1 + v2 * v2))
        return out

    def _inverse_jacobian_scalar(self, pose, lengths) -> tuple:
        """J_k⁻¹ at ``pose`` (Eq. A.4) as nested tuples; uses Ψ from the last lengths call."""
        x, y, z, rx, ry, rz = pose
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._psi
        e = euler_rate_matrix(rx, ry, rz)
        jac = np.empty((6, 6))
        for j, (a0, a1, a2, o0, o1, o2) in enumerate(self._pins):
            m0 = r00 * a0 + r01 * a1 + r02 * a2
            m1 = r10 * a0 + r11 * a1 + r12 * a2
            m2 = r20 * a0 + r21 * a1 + r22 * a2
            inv = 1.0 / lengths[j]
            n0, n1, n2 = (m0 + o0 + x) * inv, (m1 + o1 + y) * inv, (m2 + o2 + z) * inv
            jac[j, :3] = n0, n1, n2
            jac[j, 3:] = (m1 * n2 - m2 * n1, m2 * n0 - m0 * n2, m0 * n1 - m1 * n0)
        jac[:, 3:] = jac[:, 3:] @ e
        try:
            inverse = np.linalg.inv(jac)
        except np.linalg.LinAlgError:
            raise KinematicsError("kinematic Jacobian is singular at the current pose") from None
        if not np.all(np.isfinite(inverse)):
            raise KinematicsError("kinematic Jacobian is singular at the current pose")
        return tuple(tuple(row) for row in inverse.tolist())

    def forward(self, strokes, guess=None) -> np.ndarray:
        """Pose for measured strokes: modified Newton-Raphson with J_k (App. A, Fig. A.1).

        Warm-started from ``guess`` or the last solved pose, re-using the last
        J_k⁻¹ while it contracts the residual at least tenfold per iteration
        (re-evaluated otherwise). Converges until every length residual is
        ≤ 1e-12 m, or raises :class:`KinematicsError` (never a wrong pose).
        """
        strokes = as_pose(strokes, "strokes")
        target = (strokes + self.l0).tolist()
        if guess is not None:
            pose = self._to_box(as_pose(guess, "guess")).tolist()
            self._jinv = None
        else:
            pose = list(self._last_pose)
        jinv = self._jinv
        previous = math.inf
        lengths = self._lengths_scalar(pose)
        for iteration in range(MAX_ITERATIONS + 1):
            res = list(map(operator.sub, target, lengths))
            worst = max(map(abs, res))
            if worst <= LENGTH_TOLERANCE_M:
                self.last_iterations = iteration
                self._last_pose = pose
                self._jinv = jinv
                return self._to_user(np.array(pose))
            if iteration == MAX_ITERATIONS or not math.isfinite(worst):
                break
            if jinv is None or worst > 0.1 * previous:
                jinv = self._inverse_jacobian_scalar(pose, lengths)
            previous = worst
            r0, r1, r2, r3, r4, r5 = res
            step = [a * r0 + b * r1 + c * r2 + d * r3 + e * r4 + f * r5
                    for a, b, c, d, e, f in jinv]
            if max(map(abs, step)) > _MAX_STEP:
                break
            pose = list(map(operator.add, pose, step))
            lengths = self._lengths_scalar(pose)
        self._last_pose = [0.0] * 6
        self._jinv = None
        raise KinematicsError(
            f"forward kinematics did not converge for strokes {strokes.tolist()} "
            f"(residual {worst:.3e} m); the strokes may be outside the box's reachable space")

    def forward_many(self, strokes) -> np.ndarray:
        """Poses for many stroke sets (N, 6), each warm-started from the previous."""
        strokes = np.array(strokes, dtype=float)
        if strokes.ndim != 2 or strokes.shape[1] != 6:
            raise ValueError(f"strokes must have shape (N, 6), got {strokes.shape}")
        return np.array([self.forward(s) for s in strokes])

    # ---- loads -------------------------------------------------------------------
    def _load_matrix(self, pose) -> np.ndarray:
        """W with [F; M] = W f: columns [n_j; r_j × n_j] (box axes)."""
        box = self._to_box(as_pose(pose))
        vec, lengths, arms = self._vectors(box)
        normals = vec / lengths[:, None]
        return np.hstack((normals, np.cross(arms, normals))).T

    def loads_to_cartesian(self, forces_n, pose) -> np.ndarray:
        """Actuator forces (N, + pushing the platform) -> [Fx, Fy, Fz, Mx, My, Mz]."""
        loads = self._load_matrix(pose) @ as_pose(forces_n, "forces")
        return self._loads_to_user(loads)

    def loads_to_actuators(self, loads, pose) -> np.ndarray:
        """Cartesian loads at the control point -> actuator forces (N)."""
        loads = as_pose(loads, "loads")
        if self._alignment is not None:
            a = self._alignment
            loads = np.concatenate((a @ loads[:3], a @ loads[3:]))
        return np.linalg.solve(self._load_matrix(pose), loads)

    def _loads_to_user(self, loads: np.ndarray) -> np.ndarray:
        if self._alignment is None:
            return loads
        a = self._alignment
        return np.concatenate((a.T @ loads[:3], a.T @ loads[3:]))
