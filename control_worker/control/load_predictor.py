"""What the load iteration of a mixed-mode step can predict from earlier steps (beyond §5.3).

The report's directional ramp moves only the displacement-controlled axes D and
leaves the load-controlled axes L where they were (Eq. 5.8); the iterative
ramps of Eq. 5.14 then close the load error, one ramp-hold each. Two things
learned across steps let most steps converge in the directional ramp or after
one iterative ramp:

- **the directional prediction**: the load axes move in the directional ramp
  by Δu_L = K̃_LL⁻¹·(f̃_Lᵗ − f̃_L^last − K̃_LD·Δu_D), capped (the Broyden
  Jacobian K̃ of Eq. 5.9 kept across steps). K̃_LD is a secant: with a lateral
  drift x the geometric (P-Δ) coupling makes ∂f_z/∂x proportional to x, so the
  last step's secant has the wrong sign once the drift crosses zero. The
  secant of each directional ramp is kept with its midpoint; when a single
  displacement axis moved between two midpoints, the change of the secant
  along it is its curvature, and the next step's secant is extrapolated to the
  new midpoint. Only moves of ``INFORMATIVE_MOVE`` noise floors measure a
  secant: below that (a hybrid step's increments) K̃_LD·Δu_D is left out, and
  the load axes stay put (Eq. 5.8) unless the last load is outside its
  tolerance (a first step, a new held load).
- **the follow ratio**: a ramp-hold leaves each piston anywhere within its
  stroke tolerance, and there the servo loop's force-dependent lag takes up
  part of a small command increment: on the RC pier about half of an
  iterative ramp's z command reaches the control point. ρ = measured /
  commanded increment of each load axis over the iterative ramps, and the lag
  (1 − ρ)·|command| of such an increment; Eq. 5.14's G̃·K̃⁻¹·e (what the
  control point should move) is commanded as G̃·K̃⁻¹·e / ρ, the addition at
  most the lag: a large increment brings the integrator in and follows.

Measured (seeds 0-2; iterative ramps per step, mean / max): the RC-pier
protocol of Fig. 5.13 2.31 / 4 → 0.76-0.92 / 2-3; the aluminium column of
Fig. 5.11 1.83 / 3 → 0.63 / 2; the skew-bridge hybrid run (1990 steps) 0.11-0.12
/ 4-5 → 0.11-0.12 / 3.
"""

from __future__ import annotations

import numpy as np

FOLLOW_RATIO_BOUNDS = (0.3, 1.0)   # ρ outside this is noise or an overshoot, not the servo
FOLLOW_SMOOTHING = 0.5             # weight of the newest ratio in the running estimate
#: A move of this many noise floors (0.3 mm, 2 mrad) measures a secant, or between two
#: midpoints its change. A hybrid step's increments are smaller: what their secants
#: measure is mostly where each piston stopped within its stroke tolerance.
INFORMATIVE_MOVE = 100.0


class LoadPredictor:
    """Predictions for the load-controlled axes of a mixed-mode controller.

    Parameters
    ----------
    max_increment : array_like, shape (6,)
        Cap on any predicted command increment per axis (m, rad).
    noise_floor : array_like, shape (6,)
        Measured increments below this are noise (m, rad).
    load_tolerance : array_like, shape (6,)
        ef̃ of Eq. 5.18 (N, N·m).
    """

    def __init__(self, max_increment, noise_floor, load_tolerance=(50.0,) * 6):
        self.load_tolerance = np.array(load_tolerance, dtype=float)
        self.max_increment = np.array(max_increment, dtype=float)
        self.noise_floor = np.array(noise_floor, dtype=float)
        self.follow_ratio = np.ones(6)
        self.lag = np.zeros(6)                   # |commanded| − |measured| of a small increment
        self.curvature = np.zeros((6, 6))       # ∂K̃[l, j]/∂u_j (N/m² for a force over a drift)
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
        informative = np.max(np.abs(du) / self.noise_floor[shown], initial=0.0) >= INFORMATIVE_MOVE
        if informative:
            coupling = self._secant_at(stiffness, last_u + _on(shown, du / 2), axes, shown)
        else:
            coupling = np.zeros((len(axes), len(shown)))     # a secant of noise predicts noise
        self._ramp_start = last_u.copy()
        expected = target[axes] - last_f[axes] - coupling @ du    # the error with L held (Eq. 5.8)
        if not informative and np.all(np.abs(expected) <= self.load_tolerance[axes]):
            return np.zeros(len(axes))               # Eq. 5.8 will do: the tolerance absorbs it
        sub = stiffness[np.ix_(axes, axes)]
        try:
            step = np.linalg.solve(sub, expected)
        except np.linalg.LinAlgError:
            step = expected / np.diag(sub)
        return np.clip(step, -self.max_increment[axes], self.max_increment[axes])

    def directional_done(self, stiffness: np.ndarray, measured: np.ndarray, axes: list[int]) -> None:
        """Keep the secant K̃_LD of the directional ramp just updated, at its midpoint
        (when the ramp moved far enough to measure one)."""
        start, self._ramp_start = self._ramp_start, None
        if start is None or np.max(np.abs(measured - start) / self.noise_floor) < INFORMATIVE_MOVE:
            return
        midpoint = (start + measured) / 2
        rows = stiffness[axes].copy()
        if self._secant is not None:
            _, before, old_rows = self._secant
            self._learn_curvature(midpoint - before, rows - old_rows, axes)
        self._secant = (list(axes), midpoint, rows)

    def _learn_curvature(self, moved: np.ndarray, change: np.ndarray, axes: list[int]) -> None:
        """The change of the secant along the one displacement axis that moved."""
        far = np.abs(moved) > INFORMATIVE_MOVE * self.noise_floor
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
        extra = np.clip(wanted * (1.0 / self.follow_ratio[axes] - 1.0), -self.lag[axes], self.lag[axes])
        return np.clip(wanted + extra, -self.max_increment[axes], self.max_increment[axes])

    def followed(self, commanded: np.ndarray, measured: np.ndarray, axes: list[int]) -> None:
        """Update ρ and the lag from an iterative ramp: its command and measured increments on L."""
        for axis, c, m in zip(axes, commanded, measured):
            if abs(c) <= self.noise_floor[axis]:
                continue
            ratio = float(np.clip(m / c, *FOLLOW_RATIO_BOUNDS))
            self.follow_ratio[axis] += FOLLOW_SMOOTHING * (ratio - self.follow_ratio[axis])
            self.lag[axis] += FOLLOW_SMOOTHING * ((1.0 - ratio) * abs(c) - self.lag[axis])


def _on(axes: list[int], values: np.ndarray) -> np.ndarray:
    """A six-vector with ``values`` on ``axes`` and zeros elsewhere."""
    out = np.zeros(6)
    out[axes] = values
    return out
