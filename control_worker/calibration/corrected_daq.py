"""LVDT gain corrections applied in the DAQ's engineering units.

A calibrated LVDT gain g_j (reading = (1 + g_j)·stroke) is a channel constant,
like the DAQ's volts-to-metres factor: this wrapper divides the stroke and
servo-error readings by 1 + g_j and multiplies the commands by it, so the
controller above it works in true strokes.
"""

from __future__ import annotations

import numpy as np

from control_worker.calibration.sensitivity import CalibrationError
from control_worker.hardware.daq import Daq, Pressure

MAX_GAIN_ERROR = 0.05   # |g| above this is a wrong channel factor, not a calibration


class GainCorrectedDaq:
    """``daq`` with its six stroke channels divided by 1 + ``gains``.

    Parameters
    ----------
    daq : Daq
    gains : array_like, shape (6,)
        g_j, dimensionless, |g_j| ≤ ``MAX_GAIN_ERROR``.
    """

    def __init__(self, daq: Daq, gains):
        values = np.asarray(gains, dtype=float)
        if values.shape != (6,) or not np.all(np.isfinite(values)) or np.any(np.abs(values) > MAX_GAIN_ERROR):
            raise CalibrationError(f"LVDT gain errors must be six finite numbers within ±{MAX_GAIN_ERROR}")
        self.daq = daq
        self.gains = values
        self._scale = (1.0 + values).tolist()

    @property
    def period_s(self) -> float:
        """The wrapped DAQ's sample period, s."""
        return self.daq.period_s

    def read_strokes(self) -> list[float]:
        return [r / k for r, k in zip(self.daq.read_strokes(), self._scale)]

    def read_forces(self) -> list[float]:
        return self.daq.read_forces()

    def read_servo_errors(self) -> list[float]:
        return [e / k for e, k in zip(self.daq.read_servo_errors(), self._scale)]

    def read_commands(self) -> list[float] | None:
        """The command the DAQ outputs now, in these units (None if it cannot tell)."""
        read = getattr(self.daq, "read_commands", None)
        raw = None if read is None else read()
        return None if raw is None else [c / k for c, k in zip(raw, self._scale)]

    def write_commands(self, strokes_m) -> None:
        self.daq.write_commands([c * k for c, k in zip(strokes_m, self._scale)])

    def set_pressure(self, state: Pressure) -> None:
        self.daq.set_pressure(state)

    @property
    def pressure(self) -> Pressure:
        return self.daq.pressure

    def emergency_stop(self) -> None:
        self.daq.emergency_stop()

    def tick(self) -> float:
        return self.daq.tick()
