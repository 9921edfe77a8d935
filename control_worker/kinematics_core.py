"""The per-tick kinematics of one geometry, in the box frame, on plain floats.

:class:`ScalarCore` is the reference implementation: Eq. (4.9), the rows of
J_k (Eq. A.4), the modified Newton-Raphson of the forward solution (App. A,
Fig. A.1), the plant's one-step pose following, and the two load transforms
with the cached J_k. ``control_worker/_kernels.c`` compiles the same
algorithm, step for step, as ``_kernels.KinematicsCore``; the tests hold the
two to each other. :func:`core_class` picks the compiled one when it is built
(see :mod:`control_worker.compiled`).

Both take trusted input (six finite floats, validated by
:class:`~control_worker.kinematics.Kinematics`), and ``forward`` / ``follow``
return ``None`` when there is no solution: :attr:`failure` says why, and the
caller raises. Nothing here ever returns a wrong pose.
"""

from __future__ import annotations

import math
import operator

import numpy as np

from control_worker.compiled import kernel

LENGTH_TOLERANCE_M = 1e-12
MAX_ITERATIONS = 50
JACOBIAN_REFRESH = 1e-4  # m or rad of pose change before J_k is re-evaluated
FOLLOW_STEP = 1e-5       # largest motion one follow() step takes, m or rad
FOLLOW_REFRESH = 1e-5    # pose change before follow() re-evaluates J_k, m or rad
MAX_STEP = 0.2           # largest Newton correction taken per iteration, m or rad

SINGULAR = "singular"      # values of ``failure``
DIVERGED = "diverged"


def _matvec(rows, vector) -> list[float]:
    """6x6 matrix (tuple of row tuples) times 6-vector on floats."""
    r0, r1, r2, r3, r4, r5 = vector
    return [a * r0 + b * r1 + c * r2 + d * r3 + e * r4 + f * r5 for a, b, c, d, e, f in rows]


def _matvec3(rows, vector) -> list[float]:
    """3x3 matrix times 3-vector on floats."""
    r0, r1, r2 = vector
    return [a * r0 + b * r1 + c * r2 for a, b, c in rows]


class ScalarCore:
    """Forward kinematics state of one geometry (box frame, control point v0).

    Parameters
    ----------
    pins : sequence of 6 sequences of 6 floats
        Per actuator ``(r0j, v0 − q0j)``: the platform pin from the control
        point (Eq. 4.5) and the control point from the base pin.
    l0 : sequence of 6 floats
        Initial lengths (m).
    """

    def __init__(self, pins, l0):
        self._pins = tuple(tuple(float(v) for v in p) for p in pins)
        self._l0 = [float(v) for v in l0]
        if len(self._pins) != 6 or any(len(p) != 6 for p in self._pins) or len(self._l0) != 6:
            raise ValueError("a core needs 6 pins of 6 floats and 6 initial lengths")
        self._psi: tuple = ()
        self._jinv: tuple | None = None
        self._drift = 0.0       # bound on the pose change since J_k was evaluated
        self.last_pose = [0.0] * 6
        self._last_target: list[float] | None = None
        self.last_iterations = 0
        self.last_residual = 0.0
        self.failure = ""

    # ---- Eq. (4.9) and Eq. (A.4) ------------------------------------------------------
    def lengths(self, pose) -> list[float]:
        """Eq. (4.9) on floats; also leaves Ψ in ``self._psi`` for the Jacobian."""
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
        return out

    def jacobian_rows(self, pose) -> list[tuple]:
        """Rows of J_k at ``pose`` (Eq. A.4): row j is [n_j, (r_j × n_j)ᵀ·E(θ)]."""
        return self._rows(pose, self.lengths(pose))

    def _rows(self, pose, lengths) -> list[tuple]:
        """:meth:`jacobian_rows` with Ψ and the lengths at ``pose`` already known."""
        x, y, z, rx, ry, rz = pose
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = self._psi
        cy, sy, cz, sz = math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
        e00, e10, e20, e01, e11 = cz * cy, sz * cy, -sy, -sz, cz       # E(θ): ω = E·θ̇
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

    def _refresh(self, pose, lengths) -> bool:
        """Cache J_k⁻¹, J_k⁻ᵀ and Eᵀ at ``pose``; False if J_k is singular."""
        rows = self._rows(pose, lengths)
        try:
            inverse = np.linalg.inv(np.array(rows)).tolist()
        except np.linalg.LinAlgError:
            inverse = None
        if inverse is None or not math.isfinite(sum(map(sum, inverse))):
            self.failure = SINGULAR
            return False
        cy, sy, cz, sz = (math.cos(pose[4]), math.sin(pose[4]), math.cos(pose[5]), math.sin(pose[5]))
        self._jinv = tuple(map(tuple, inverse))
        self._jinv_t = tuple(zip(*inverse))
        self._e_t = ((cz * cy, sz * cy, -sy), (-sz, cz, 0.0), (0.0, 0.0, 1.0))
        self._drift = 0.0
        return True

    def _stale(self) -> bool:
        """True when J_k was never evaluated or the pose may have moved more than
        ``JACOBIAN_REFRESH`` since (bounded by the sum of the Newton steps)."""
        return self._jinv is None or self._drift > JACOBIAN_REFRESH

    # ---- actuator -> Cartesian ----------------------------------------------------------
    def forward(self, strokes, guess=None) -> list[float] | None:
        """Pose for strokes: modified Newton-Raphson warm-started from ``guess``
        or the last pose, re-using J_k⁻¹ while the pose stays within
        ``JACOBIAN_REFRESH`` of where it was evaluated and the residual
        contracts at least tenfold per iteration; ``None`` unless every length
        residual ends ≤ 1e-12 m."""
        self.failure = ""
        target = list(map(operator.add, strokes, self._l0))
        if guess is not None:
            pose = [float(v) for v in guess]
            self._jinv = self._last_target = None
        else:
            pose = self.last_pose
        if self._stale() and not self._refresh(pose, self.lengths(pose)):
            return None
        previous = math.inf
        for iteration in range(MAX_ITERATIONS + 1):
            if iteration == 0 and self._last_target is not None:
                # The last pose solved the last target to 1e-12 m: its residual
                # is known without evaluating Eq. (4.9) again.
                res = list(map(operator.sub, target, self._last_target))
                worst = max(map(abs, res))
                if worst == 0.0:
                    self.last_iterations = 0
                    return list(pose)          # a copy: the caller may keep or change it
            else:
                lengths = self.lengths(pose)
                res = list(map(operator.sub, target, lengths))
                worst = max(map(abs, res))
                if worst <= LENGTH_TOLERANCE_M:
                    self.last_iterations, self.last_residual = iteration, worst
                    self.last_pose, self._last_target = pose, target
                    return list(pose)
                if worst > 0.1 * previous and not self._refresh(pose, lengths):
                    return None
            if iteration == MAX_ITERATIONS or not math.isfinite(worst):
                break
            previous = worst
            step = _matvec(self._jinv, res)
            largest = max(map(abs, step))
            if largest > MAX_STEP:            # far from the solution: a damped step
                step = [v * (MAX_STEP / largest) for v in step]
                largest = MAX_STEP
            self._drift += largest
            pose = list(map(operator.add, pose, step))
        self.last_pose, self._last_target, self._jinv = [0.0] * 6, None, None
        self.failure, self.last_residual = DIVERGED, worst
        return None

    def tick_loads(self, forces) -> list[float] | None:
        """Loads [F; M] at the last pose, exact: J_k evaluated there (Eq. A.4),
        F = (J_kᵀf)[:3], M = E⁻ᵀ(J_kᵀf)[3:]; ``None`` at θy = ±90° (E singular)."""
        pose = self.last_pose
        cy = math.cos(pose[4])
        if cy == 0.0:
            self.failure = SINGULAR
            return None
        rows = self.jacobian_rows(pose)
        g = [sum(row[k] * f for row, f in zip(rows, forces)) for k in range(6)]     # J_kᵀ f
        sy, cz, sz = math.sin(pose[4]), math.cos(pose[5]), math.sin(pose[5])
        # E⁻¹ = [[cz/cy, sz/cy, 0], [−sz, cz, 0], [cz·sy/cy, sz·sy/cy, 1]] (ZYX rates).
        e_inv_t = ((cz / cy, -sz, cz * sy / cy), (sz / cy, cz, sz * sy / cy), (0.0, 0.0, 1.0))
        return g[:3] + _matvec3(e_inv_t, g[3:])

    # ---- the plant's view: a pose that follows continuously moving strokes -------------
    def follow(self, strokes) -> list[float] | None:
        """Pose for strokes that moved a little since the last call: one Newton
        step with J_k⁻¹ evaluated within ``FOLLOW_REFRESH`` of the last pose
        (the error left, ≈ 1e-11 m for a 1 kHz tick, is corrected at the next
        call, not accumulated); a motion over ``FOLLOW_STEP`` falls back to
        :meth:`forward`."""
        pose = self.last_pose
        lengths = self.lengths(pose)
        if (self._jinv is None or self._drift > FOLLOW_REFRESH) and not self._refresh(pose, lengths):
            return None
        res = [s + l0 - l for s, l0, l in zip(strokes, self._l0, lengths)]
        step = _matvec(self._jinv, res)
        largest = max(map(abs, step))
        if not largest <= FOLLOW_STEP:        # too far, or not a number: the iterated solve
            return self.forward(strokes)
        self._drift += largest
        self.last_pose, self._last_target = list(map(operator.add, pose, step)), None
        return list(self.last_pose)

    def follow_forces(self, loads) -> list[float]:
        """Actuator forces carrying ``loads`` at the last :meth:`follow` pose:
        f = J_k⁻ᵀ·[F; Eᵀ M] (the statics of Eq. A.4)."""
        generalized = list(loads[:3]) + _matvec3(self._e_t, loads[3:])
        return _matvec(self._jinv_t, generalized)


def core_class():
    """The compiled core when it is built and not disabled, else :class:`ScalarCore`."""
    return kernel("KinematicsCore") or ScalarCore
