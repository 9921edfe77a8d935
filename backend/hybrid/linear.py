"""The linear part of the model (M, C, K): modes and Rayleigh damping from two modal ratios.

Rayleigh damping C = a₀·M + a₁·K with ζᵢ = a₀/(2ωᵢ) + a₁·ωᵢ/2 at two circular
frequencies ωᵢ (rad/s), given either as periods (s) or as mode numbers (1 =
the longest period) of the undamped system (M, K).
"""

from __future__ import annotations

import numpy as np


class LinearModelError(ValueError):
    """A mass, stiffness or damping the linear model cannot use."""


def natural_frequencies(mass, stiffness) -> np.ndarray:
    """Circular frequencies ω (rad/s) of K·φ = ω²·M·φ, ascending.

    Raises
    ------
    LinearModelError
        M not symmetric positive definite, or K with a negative eigenvalue.
    """
    m = np.asarray(mass, dtype=float)
    k = np.asarray(stiffness, dtype=float)
    try:
        chol = np.linalg.cholesky(0.5 * (m + m.T))
    except np.linalg.LinAlgError as error:
        raise LinearModelError("the mass matrix must be symmetric positive definite") from error
    inv = np.linalg.inv(chol)
    eig = np.linalg.eigvalsh(inv @ (0.5 * (k + k.T)) @ inv.T)
    if eig[0] < -1e-9 * max(1.0, abs(eig[-1])):
        raise LinearModelError("the stiffness has a negative eigenvalue: the structure is unstable")
    return np.sqrt(np.clip(eig, 0.0, None))


def rayleigh_coefficients(ratios, omegas) -> tuple[float, float]:
    """(a₀ in 1/s, a₁ in s) that give damping ratios ζ₁, ζ₂ at ω₁ ≠ ω₂ (rad/s)."""
    (z1, z2), (w1, w2) = (float(r) for r in ratios), (float(w) for w in omegas)
    if not (w1 > 0 and w2 > 0 and abs(w1 - w2) > 1e-9 * max(w1, w2)):
        raise LinearModelError(f"Rayleigh damping needs two distinct frequencies > 0, got {w1}, {w2} rad/s")
    a1 = 2.0 * (z2 * w2 - z1 * w1) / (w2 * w2 - w1 * w1)
    a0 = 2.0 * z1 * w1 - a1 * w1 * w1
    return a0, a1


def rayleigh_damping(mass, stiffness, ratios, periods_s=None, modes=None) -> np.ndarray:
    """C = a₀·M + a₁·K (N·s/m) from two ratios at two periods (s) or two mode numbers.

    Parameters
    ----------
    mass, stiffness : array_like, (n, n)
        M (kg) and K (N/m); K also gives the mode periods.
    ratios : (float, float)
        ζ₁, ζ₂ (fractions of critical).
    periods_s : (float, float), optional
        T₁, T₂ (s). Exactly one of ``periods_s`` and ``modes``.
    modes : (int, int), optional
        Mode numbers i, j (1 = the longest period).
    """
    m = np.asarray(mass, dtype=float)
    k = np.asarray(stiffness, dtype=float)
    if (periods_s is None) == (modes is None):
        raise LinearModelError("Rayleigh damping takes either periods_s or modes")
    if periods_s is not None:
        omegas = [2.0 * np.pi / float(t) for t in periods_s]
    else:
        frequencies = natural_frequencies(m, k)
        if any(not 1 <= i <= len(frequencies) for i in modes):
            raise LinearModelError(f"Rayleigh modes must be 1-{len(frequencies)}, got {list(modes)}")
        omegas = [frequencies[i - 1] for i in modes]
    a0, a1 = rayleigh_coefficients(ratios, omegas)
    return a0 * m + a1 * k

