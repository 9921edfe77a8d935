"""Transducers of the simulated box: LVDTs, load cells, the external DMM.

Each reading is the true value plus Gaussian noise, clipped to the channel's
range and quantised by an ``adc_bits`` converter spanning that range
(:func:`quantise_reference`, compiled as ``_kernels.quantise``).
"""

from __future__ import annotations

import math

import numpy as np

from control_worker.compiled import kernel
from control_worker.simulation.config import SensorModel
from control_worker.simulation.errors import KinematicErrors


def quantise_reference(values, noise, full_scale, per_step, step) -> list[float]:
    """``values + noise`` clipped to ±``full_scale`` and rounded to the ADC
    ``step`` (``per_step`` = 1/step), channel by channel. A NaN stays NaN (a
    broken channel must trip the limit checks, not read as full scale)."""
    floor = math.floor
    out = []
    for v, e, fs, k, q in zip(values, noise, full_scale, per_step, step):
        v += e
        out.append(floor(max(-fs, min(fs, v)) * k + 0.5) * q if v == v else v)
    return out


class Channels:
    """Six noisy, quantised channels with symmetric full-scale ranges.

    Parameters
    ----------
    full_scale : array_like, shape (6,)
        Half range of each channel (m or N).
    noise : float
        Standard deviation of the noise, same unit.
    bits : int
        ADC resolution over the full range 2·full_scale.
    rng : numpy.random.Generator
    """

    _BLOCK = 4096  # noise samples drawn at once: one numpy call per 4096 readings

    def __init__(self, full_scale, noise: float, bits: int, rng: np.random.Generator):
        self.full_scale = [float(v) for v in full_scale]
        self.step = [2.0 * v / 2**bits for v in self.full_scale]
        self._per_step = [1.0 / v for v in self.step]
        self.noise = float(noise)
        self._rng = rng
        self._noise: list[list[float]] = []
        self._quantise = kernel("quantise") or quantise_reference

    def read(self, true_values) -> list[float]:
        """One reading of the six channels (new list, same unit as ``true_values``)."""
        if not self._noise:
            self._noise = (self._rng.normal(0.0, self.noise, (self._BLOCK, 6))).tolist()
        return self._quantise(true_values, self._noise.pop(), self.full_scale, self._per_step, self.step)


class ExternalPoseSensor:
    """Krypton-DMM-like measurement of the true control-point pose (§3.5).

    Position noise σ = ``external_noise_m`` on x, y, z; rotations get the noise
    of targets ``external_arm_m`` apart (σ_θ = √2·σ / arm). With ``errors`` the
    instrument is misaligned (:meth:`KinematicErrors.to_instrument`) and every
    reading carries their constant bias on top of the noise.
    """

    def __init__(self, model: SensorModel, rng: np.random.Generator, errors: KinematicErrors | None = None):
        self._sigma = np.array([model.external_noise_m] * 3
                               + [np.sqrt(2.0) * model.external_noise_m / model.external_arm_m] * 3)
        self._rng = rng
        misaligned = errors is not None and np.any(errors.frame)
        self._to_instrument = errors.to_instrument if misaligned else None
        self._bias = None if errors is None or not np.any(errors.bias) else errors.bias

    def read(self, true_pose) -> np.ndarray:
        pose = np.asarray(true_pose, dtype=float)
        if self._to_instrument is not None:
            pose = self._to_instrument(pose)
        if self._bias is not None:
            pose = pose + self._bias
        return pose + self._rng.normal(0.0, 1.0, 6) * self._sigma
