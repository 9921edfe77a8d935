"""The alpha operator-splitting integrator with the I-modification (report §2.3.2).

The report's notation: α ∈ [−1/3, 0] (Eq. 2.8; OpenSees's ``AlphaOS`` takes 1 + α),
β = (1 − α)²/4 (Eq. 2.6), γ = (1 − 2α)/2 (Eq. 2.7). One step is split in two so
that a coordinator can impose the predictor on its substructures in between::

    x̃, ṽ = integrator.predict()              # Eqs. 2.9, 2.10
    r̃ = Σ substructure forces at x̃            # Eq. 2.11 is the substructure's job
    integrator.correct(r̃, f_next)            # Eqs. 2.12-2.15, then 2.4 and 2.5

The state at step n is (x_n, v_n, a_n, r_n, f_n), r_n the corrected restoring force
of Eq. 2.12. Eq. 2.15 is written with the step-n predictors r̃_n and ṽ_n; by Eqs.
2.5 and 2.12 at step n, α·(r̃_n + C·ṽ_n + (γΔt·C + βΔt²·K^I)·a_n) = α·(r_n + C·v_n),
which is the form used here (no predictor has to be kept across steps).
"""

from __future__ import annotations

import numpy as np

ALPHA_MIN = -1.0 / 3.0


class IntegratorError(ValueError):
    """Parameters or vectors the integrator cannot use; the message says which."""


def newmark_parameters(alpha: float) -> tuple[float, float]:
    """(β, γ) of Eqs. 2.6-2.7 for the report's α ∈ [−1/3, 0] (Eq. 2.8)."""
    alpha = float(alpha)
    if not ALPHA_MIN <= alpha <= 0.0:
        raise IntegratorError(f"alpha must be in [-1/3, 0] (report Eq. 2.8), got {alpha}")
    return (1.0 - alpha) ** 2 / 4.0, (1.0 - 2.0 * alpha) / 2.0


class AlphaOS:
    """Alpha-OS for M·a + C·v + r(x) = f with the initial stiffness K^I (Eqs. 2.3-2.15).

    Parameters
    ----------
    mass, damping, initial_stiffness : array_like, (n, n)
        M (kg), C (N·s/m) and K^I (N/m) over the global DOFs.
    dt_s : float
        Δt, the integration time step (s).
    alpha : float
        The report's α ∈ [−1/3, 0].
    displacement, velocity : array_like, (n,), optional
        x_0 (m) and v_0 (m/s); zero by default.
    restoring_force, force : array_like, (n,), optional
        r_0 = r(x_0) and f_0 (N); zero by default. a_0 solves Eq. 2.2 at n = 0.
    """

    def __init__(self, mass, damping, initial_stiffness, dt_s, alpha,
                 displacement=None, velocity=None, restoring_force=None, force=None):
        self.mass = _square(mass, "mass")
        n = self.mass.shape[0]
        self.damping = _square(damping, "damping", n)
        self.initial_stiffness = _square(initial_stiffness, "initial_stiffness", n)
        dt_s = float(dt_s)
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise IntegratorError(f"dt_s must be a finite time step > 0 s, got {dt_s}")
        self.dt_s = dt_s
        self.alpha = float(alpha)
        self.beta, self.gamma = newmark_parameters(alpha)
        self.n = n
        a, b, g, dt = self.alpha, self.beta, self.gamma, dt_s
        # Eq. 2.14, factorised once (inverted: n is small, a matvec per step is cheapest).
        m_hat = self.mass + g * dt * (1 + a) * self.damping + b * dt * dt * (1 + a) * self.initial_stiffness
        try:
            self._m_hat_inv = np.linalg.inv(m_hat)
        except np.linalg.LinAlgError as error:
            raise IntegratorError("the equivalent mass M̂ of Eq. 2.14 is singular: "
                                  "check the mass matrix") from error
        self._c_now = (1 + a) * self.damping
        self._c_last = a * self.damping
        zero = np.zeros(n)
        self.displacement = _vector(displacement, "displacement", n, zero)
        self.velocity = _vector(velocity, "velocity", n, zero)
        self.restoring_force = _vector(restoring_force, "restoring_force", n, zero)
        self.force = _vector(force, "force", n, zero)
        try:
            self.acceleration = np.linalg.solve(
                self.mass, self.force - self.damping @ self.velocity - self.restoring_force)
        except np.linalg.LinAlgError as error:
            raise IntegratorError("the mass matrix is singular") from error

    def predict(self) -> tuple[np.ndarray, np.ndarray]:
        """(x̃_{n+1}, ṽ_{n+1}): Eqs. 2.9 and 2.10. Nothing changes."""
        dt = self.dt_s
        x_pred = self.displacement + dt * self.velocity + (dt * dt * (0.5 - self.beta)) * self.acceleration
        v_pred = self.velocity + (dt * (1.0 - self.gamma)) * self.acceleration
        return x_pred, v_pred

    def correct(self, predictor_force, next_force) -> None:
        """Commit step n+1 from r̃_{n+1} (N, at the predictor) and f_{n+1} (N).

        Eqs. 2.13-2.15 give a_{n+1}; Eqs. 2.4, 2.5 x_{n+1}, v_{n+1}; Eq. 2.12 r_{n+1}.
        """
        r_pred = _vector(predictor_force, "predictor_force", self.n)
        f_next = _vector(next_force, "next_force", self.n)
        a, dt = self.alpha, self.dt_s
        x_pred, v_pred = self.predict()
        f_hat = ((1 + a) * f_next - a * self.force + a * self.restoring_force - (1 + a) * r_pred
                 + self._c_last @ self.velocity - self._c_now @ v_pred)
        acc = self._m_hat_inv @ f_hat
        displacement = x_pred + (self.beta * dt * dt) * acc
        self.restoring_force = r_pred + self.initial_stiffness @ (displacement - x_pred)
        self.displacement = displacement
        self.velocity = v_pred + (self.gamma * dt) * acc
        self.acceleration = acc
        self.force = f_next

    def step(self, restoring_force, next_force) -> None:
        """One whole step: ``restoring_force(x̃)`` (callable, N) at the predictor, then
        :meth:`correct` with f_{n+1} (N)."""
        x_pred, _ = self.predict()
        self.correct(restoring_force(x_pred), next_force)


def _square(values, what, n=None) -> np.ndarray:
    m = np.array(values, dtype=float)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or (n is not None and m.shape[0] != n):
        size = f"{n}×{n}" if n is not None else "square"
        raise IntegratorError(f"{what} must be a {size} matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise IntegratorError(f"{what} must be finite")
    return m


def _vector(values, what, n, default=None) -> np.ndarray:
    if values is None and default is not None:
        return default.copy()
    v = np.array(values, dtype=float)
    if v.shape != (n,):
        raise IntegratorError(f"{what} must have {n} values, got shape {v.shape}")
    if not np.all(np.isfinite(v)):
        raise IntegratorError(f"{what} must be finite")
    return v
