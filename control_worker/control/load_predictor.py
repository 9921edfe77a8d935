"""What the load iteration of a mixed-mode step can predict from earlier steps (beyond §5.3).

The report's directional ramp moves only the displacement-controlled axes D and
leaves the load-controlled axes L where they were (Eq. 5.8); the iterative
ramps of Eq. 5.14 then close the load error, one ramp-hold each. Two things
learned across steps let most steps converge in the directional ramp or after
one iterative ramp:

- **the directional prediction**: the load axes move in the directional ramp
  by Δu_L = K̃_LL⁻¹·(f̃_Lᵗ − f̃_L^last − K̃_LD·Δu_D) (the Broyden Jacobian K̃ of
  Eq. 5.9 kept across steps). K̃_LD is a secant: with a lateral drift x the
  geometric (P-Δ) coupling makes ∂f_z/∂x proportional to x, so the secant of
  the last step has the wrong sign once the drift crosses zero. The secant of
  each directional ramp is kept with its midpoint; when a single displacement
  axis moved between two midpoints, the change of the secant along it is its
  curvature, and the next step's secant is extrapolated to the new midpoint.
- **the follow ratio**: a ramp-hold leaves each piston anywhere within its
  stroke tolerance, and there the servo loop's force-dependent lag takes up
  part of a small command increment: on the RC pier about half of an
  iterative ramp's z command reaches the control point. ρ = measured /
  commanded increment of each load axis, over the iterative ramps, divides
  the next increments (Eq. 5.14's G̃·K̃⁻¹·e is the increment wanted at the
  control point).
"""

from __future__ import annotations

import numpy as np

FOLLOW_RATIO_BOUNDS = (0.3, 1.0)   # ρ outside this is noise or an overshoot, not the servo
FOLLOW_SMOOTHING = 0.5             # weight of the newest ratio in the running estimate
CURVATURE_SPAN = 30.0              # midpoints this many noise floors apart measure a curvature


class LoadPredictor:
    """Predictions for the load-controlled axes of a mixed-mode controller.

    Parameters
    ----------
    max_increment : array_like, shape (6,)
        Cap on any predicted command increment per axis (m, rad).
    noise_floor : array_like, shape (6,)
        Measured increments below this are noise (m, rad).
    """

    def __init__(self, max_increment, noise_floor):
        self.max_increment = np.array(max_increment, dtype=float)
        self.noise_floor = np.array(noise_floor, dtype=float)
        self.follow_ratio = np.ones(6)
        self.curvature = np.zeros((6, 6))       # ∂K̃[l, j]/∂u_j (N/m² and kin)
        self._secant: tuple[list[int], np.ndarray, np.ndarray] | None = None  # L, midpoint, K̃_L·
        self._ramp_start: np.ndarray | None = None

    # ---- the directional ramp ---------------------------------------------------------
    def directional(self, stiffness: np.ndarray, target: np.ndarray, last_u: np.ndarray,
                    last_f: np.ndarray, axes: list[int]) -> np.ndarray:
        """The load axes' command increment for the directional ramp, capped.

        Parameters
        ----------
        stiffness : ndarray, shape (6, 6)
            K̃ after the last step.
        target : ndarray, shape (6,)
            The step's target: displacements on D, loads on L.
        last_u, last_f : ndarray, shape (6,)
            Pose (m, rad) and loads (N, N·m) measured at the end of the last ramp.
        axes : list of int
            The load-controlled axes L.

        Returns
        -------
        ndarray, shape (len(axes),)
            Δu_L (m, rad).
        """
        shown = [i for i in range(6) if i not in axes]
        du = target[shown] - last_u[shown]
        if self._secant is not None and self._secant[0] != axes:
            self._secant = None                  # other load axes: the old secant says nothing
        coupling = self._secant_at(stiffness, last_u + _on(shown, du / 2), axes, shown)
        wanted = target[axes] - last_f[axes] - coupling @ du
        sub = stiffness[np.ix_(axes, axes)]
        try:
            step = np.linalg.solve(sub, wanted)
        except np.linalg.LinAlgError:
            step = wanted / np.diag(sub)
        self._ramp_start = last_u.copy()
        return np.clip(step, -self.max_increment[axes], self.max_increment[axes])

    def directional_done(self, stiffness: np.ndarray, measured: np.ndarray, axes: list[int]) -> None:
        """Keep the secant K̃_LD of the directional ramp just updated, at its midpoint."""
        if self._ramp_start is None:
            return
        midpoint = (self._ramp_start + measured) / 2
        rows = stiffness[axes].copy()
        if self._secant is not None:
            _, before, old_rows = self._secant
            self._learn_curvature(midpoint - before, rows - old_rows, axes)
        self._secant = (list(axes), midpoint, rows)
        self._ramp_start = None

    def _learn_curvature(self, moved: np.ndarray, change: np.ndarray, axes: list[int]) -> None:
        """The change of the secant along the one displacement axis that moved."""
        far = np.abs(moved) > CURVATURE_SPAN * self.noise_floor
        far[axes] = False
        if np.count_nonzero(far) != 1:
            return
        j = int(np.flatnonzero(far)[0])
        self.curvature[axes, j] = change[:, j] / moved[j]

    def _secant_at(self, stiffness: np.ndarray, midpoint: np.ndarray, axes: list[int],
                   shown: list[int]) -> np.ndarray:
        """K̃_LD extrapolated from the last directional secant to ``midpoint``."""
        coupling = stiffness[np.ix_(axes, shown)]
        if self._secant is None:
            return coupling
        _, before, _ = self._secant
        shift = (midpoint - before)[shown]
        return coupling + self.curvature[np.ix_(axes, shown)] * shift

    # ---- the iterative ramps ----------------------------------------------------------
    def command_increment(self, wanted: np.ndarray, axes: list[int]) -> np.ndarray:
        """The command increment that moves the control point by ``wanted``, capped."""
        step = wanted / self.follow_ratio[axes]
        return np.clip(step, -self.max_increment[axes], self.max_increment[axes])

    def followed(self, commanded: np.ndarray, measured: np.ndarray, axes: list[int]) -> None:
        """Update ρ from an iterative ramp: its command and measured increments on L."""
        for axis, c, m in zip(axes, commanded, measured):
            if abs(c) <= self.noise_floor[axis]:
                continue
            ratio = float(np.clip(m / c, *FOLLOW_RATIO_BOUNDS))
            self.follow_ratio[axis] += FOLLOW_SMOOTHING * (ratio - self.follow_ratio[axis])


def _on(axes: list[int], values: np.ndarray) -> np.ndarray:
    """A six-vector with ``values`` on ``axes`` and zeros elsewhere."""
    out = np.zeros(6)
    out[axes] = values
    return out
