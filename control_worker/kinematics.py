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
MAX_ITERATIONS = 50
JACOBIAN_REFRESH = 1e-4  # m or rad of pose change before J_k is re-evaluated
FOLLOW_STEP = 1e-5       # largest motion one follow() step takes, m or rad
FOLLOW_REFRESH = 1e-5    # pose change before follow() re-evaluates J_k, m or rad
_MAX_STEP = 0.2  # largest Newton correction taken per iteration, m or rad


def _matvec(rows, vector) -> list[float]:
    """6x6 matrix (tuple of row tuples) times 6-vector on floats."""
    r0, r1, r2, r3, r4, r5 = vector
    return [a * r0 + b * r1 + c * r2 + d * r3 + e * r4 + f * r5 for a, b, c, d, e, f in rows]


def _matvec3(rows, vector) -> list[float]:
    """3x3 matrix times 3-vector on floats."""
    r0, r1, r2 = vector
    return [a * r0 + b * r1 + c * r2 for a, b, c in rows]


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
        self._pins = tuple(tuple(a) + tuple(o) for a, o in
                           zip(self._r0.tolist(), self._offset.tolist()))
        self._l0_list = self.l0.tolist()
        self._psi: tuple = ()
        self._jinv: tuple | None = None
        self._drift = 0.0       # bound on the pose change since J_k was evaluated
        self._last_pose = [0.0] * 6
        self._last_target: list[float] | None = None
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
        pose = box.tolist()
        return self._jacobian_scalar(pose, self._lengths_scalar(pose))

    # ---- actuator -> Cartesian --------------------------------------------------
    # The solver runs on plain floats: for six 3-vectors that is ~3x faster than
    # numpy here, and it is called every servo tick.
    def _lengths_scalar(self, pose, target=None) -> list[float]:
        """Eq. (4.9) on floats, or ``target − l`` when a target is given.

        Also leaves Ψ in ``self._psi`` for the Jacobian.
        """
        x, y, z, rx, ry, rz = pose
        cx, sx, cy, sy = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry)
        cz, sz = math.cos(rz), math.sin(rz)
        r00, r01, r02 = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
        r10, r11, r12 = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
        r20, r21, r22 = -sy, cy * sx, cy * cx
        self._psi = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        sqrt = math.sqrt
        out = []
        for a0, a1, a2, o0, o1, o2 in self._pins:
            v0 = r00 * a0 + r01 * a1 + r02 * a2 + o0 + x
            v1 = r10 * a0 + r11 * a1 + r12 * a2 + o1 + y
            v2 = r20 * a0 + r21 * a1 + r22 * a2 + o2 + z
            out.append(sqrt(v0 * v0 + v1 * v1 + v2 * v2))
        if target is None:
            return out
        return list(map(operator.sub, target, out))

    def _jacobian_rows(self, pose, lengths) -> list[tuple]:
        """Rows of J_k at a box-frame ``pose`` (Eq. A.4); uses Ψ from the last lengths call.

        Row j is [n_j, (r_j × n_j)ᵀ·E(θ)], the derivative of Eq. (4.9).
        """
        x, y, z, rx, ry, rz = pose
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._psi
        cy, sy, cz, sz = math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
        e00, e10, e20, e01, e11 = cz * cy, sz * cy, -sy, -sz, cz       # E(θ), see euler_rate_matrix
        rows = []
        for (a0, a1, a2, o0, o1, o2), length in zip(self._pins, lengths):
            m0 = r00 * a0 + r01 * a1 + r02 * a2
            m1 = r10 * a0 + r11 * a1 + r12 * a2
            m2 = r20 * a0 + r21 * a1 + r22 * a2
            inv = 1.0 / length
            n0, n1, n2 = (m0 + o0 + x) * inv, (m1 + o1 + y) * inv, (m2 + o2 + z) * inv
            c0, c1, c2 = m1 * n2 - m2 * n1, m2 * n0 - m0 * n2, m0 * n1 - m1 * n0
            rows.append((n0, n1, n2, c0 * e00 + c1 * e10 + c2 * e20, c0 * e01 + c1 * e11, c2))
        return rows

    def _jacobian_scalar(self, pose, lengths) -> np.ndarray:
        return np.array(self._jacobian_rows(pose, lengths))

    def _refresh_jacobian(self, pose, lengths) -> None:
        """Cache J_kᵀ, J_k⁻¹, J_k⁻ᵀ, Eᵀ and E⁻ᵀ at a box-frame ``pose`` as float tuples."""
        rows = self._jacobian_rows(pose, lengths)
        try:
            inverse = np.linalg.inv(np.array(rows)).tolist()
        except np.linalg.LinAlgError:
            raise KinematicsError("kinematic Jacobian is singular at the current pose") from None
        if not math.isfinite(sum(map(sum, inverse))):
            raise KinematicsError("kinematic Jacobian is singular at the current pose")
        cy, sy, cz, sz = (math.cos(pose[4]), math.sin(pose[4]), math.cos(pose[5]), math.sin(pose[5]))
        self._jac_t = tuple(zip(*rows))
        self._jinv = tuple(map(tuple, inverse))
        self._jinv_t = tuple(zip(*inverse))
        self._e_t = ((cz * cy, sz * cy, -sy), (-sz, cz, 0.0), (0.0, 0.0, 1.0))
        # E⁻¹ = [[cz/cy, sz/cy, 0], [−sz, cz, 0], [cz·sy/cy, sz·sy/cy, 1]] (ZYX rates).
        self._e_inv_t = ((cz / cy, -sz, cz * sy / cy), (sz / cy, cz, sz * sy / cy), (0.0, 0.0, 1.0))
        self._drift = 0.0

    def _jacobian_is_stale(self) -> bool:
        """True when J_k was never evaluated or the pose may have moved more than
        ``JACOBIAN_REFRESH`` since (bounded by the sum of the Newton steps)."""
        return self._jinv is None or self._drift > JACOBIAN_REFRESH

    def forward(self, strokes, guess=None) -> np.ndarray:
        """Pose for measured strokes: modified Newton-Raphson with J_k (App. A, Fig. A.1).

        Warm-started from ``guess`` or the last solved pose. J_k⁻¹ is re-used
        while the pose stays within ``JACOBIAN_REFRESH`` of where it was
        evaluated and the residual contracts at least tenfold per iteration.
        Converges until every length residual is ≤ 1e-12 m, or raises
        :class:`KinematicsError` (never a wrong pose).
        """
        strokes = _six_floats(strokes, "strokes")
        target = [s + l for s, l in zip(strokes, self._l0_list)]
        if guess is not None:
            pose = self._to_box(as_pose(guess, "guess")).tolist()
            self._jinv = self._last_target = None
        else:
            pose = self._last_pose
        if self._jacobian_is_stale():
            self._refresh_jacobian(pose, self._lengths_scalar(pose))
        previous = math.inf
        for iteration in range(MAX_ITERATIONS + 1):
            if iteration == 0 and self._last_target is not None:
                # The last pose solved the last target to 1e-12 m: its residual
                # is known without evaluating Eq. (4.9) again.
                res = list(map(operator.sub, target, self._last_target))
                worst = max(map(abs, res))
                if worst == 0.0:
                    self.last_iterations = 0
                    return self._to_user(np.array(pose))
            else:
                res = self._lengths_scalar(pose, target)
                worst = max(map(abs, res))
                if worst <= LENGTH_TOLERANCE_M:
                    self.last_iterations = iteration
                    self._last_pose, self._last_target = pose, target
                    return self._to_user(np.array(pose))
                if worst > 0.1 * previous:
                    self._refresh_jacobian(pose, [t - r for t, r in zip(target, res)])
            if iteration == MAX_ITERATIONS or not math.isfinite(worst):
                break
            previous = worst
            step = _matvec(self._jinv, res)
            largest = max(map(abs, step))
            if largest > _MAX_STEP:            # far from the solution: a damped step
                step = [v * (_MAX_STEP / largest) for v in step]
                largest = _MAX_STEP
            self._drift += largest
            pose = list(map(operator.add, pose, step))
        self._last_pose, self._last_target, self._jinv = [0.0] * 6, None, None
        raise KinematicsError(
            f"forward kinematics did not converge for strokes {strokes} "
            f"(residual {worst:.3e} m); the strokes may be outside the box's reachable space")

    def tick_loads(self, forces_n) -> list[float]:
        """Loads [Fx..Mz] at the last :meth:`forward` pose, from the cached J_k.

        For per-tick checks: the cache is at most ``JACOBIAN_REFRESH`` away,
        which changes the actuator directions by < 0.05 % (well below load-cell
        noise). Step results use the exact :meth:`loads_to_cartesian`.
        """
        if self._jacobian_is_stale():
            self._refresh_jacobian(self._last_pose, self._lengths_scalar(self._last_pose))
        g = _matvec(self._jac_t, forces_n)                       # J_kᵀ f
        loads = g[:3] + _matvec3(self._e_inv_t, g[3:])
        if self._alignment is None:
            return loads
        return self._rotate_loads(np.array(loads), to_box=False).tolist()

    # ---- the plant's view: a pose that follows continuously moving strokes -----------
    def follow(self, strokes_m) -> list[float]:
        """Box-frame pose for strokes that moved a little since the last call.

        One Newton step per call with J_k⁻¹ evaluated within ``FOLLOW_REFRESH``
        of the last pose: the error left is (J_k staleness 3e-5 + motion/length)
        × the motion per call, ≈ 1e-11 m for the µm of a 1 kHz tick, and it is
        corrected at the next call rather than accumulated. A larger motion
        falls back to the iterated :meth:`forward`. Also leaves J_k⁻¹ for
        :meth:`follow_forces`. Trusted input (the plant).
        """
        pose = self._last_pose
        lengths = self._lengths_scalar(pose)
        if self._jinv is None or self._drift > FOLLOW_REFRESH:
            self._refresh_jacobian(pose, lengths)
        res = [s + l0 - l for s, l0, l in zip(strokes_m, self._l0_list, lengths)]
        step = _matvec(self._jinv, res)
        largest = max(map(abs, step))
        if largest > FOLLOW_STEP:
            return self.forward(strokes_m).tolist()
        self._drift += largest
        self._last_pose, self._last_target = list(map(operator.add, pose, step)), None
        return self._last_pose

    def follow_forces(self, loads) -> list[float]:
        """Actuator forces carrying box-frame ``loads`` at the last :meth:`follow` pose:
        f = J_k⁻ᵀ·[F; Eᵀ M] (the statics of Eq. A.4)."""
        generalized = list(loads[:3]) + _matvec3(self._e_t, loads[3:])
        return _matvec(self._jinv_t, generalized)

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
