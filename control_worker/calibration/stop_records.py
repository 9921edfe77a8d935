"""Calibration stops as step-journal records.

Every stop of a calibration run in the worker (identification and
verification alike) goes to the step journal as the step that reached it,
with a ``calibration`` section: the calibration's method, the phase, the
stop's number, the strokes commanded, the LVDT strokes and the external
reading averaged there, with their standard errors. The backend archives it
with the run like any other step, so a crash loses no reading already taken,
and a real instrument's readings can be matched to the stops later by their
number or time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from control_worker.calibration.procedure import Reading
from control_worker.control.step_runner import StepResult


def _finite_or_none(values: np.ndarray) -> list[float | None]:
    """JSON values: a reading not taken (NaN, no simulated instrument) is null."""
    return [float(v) if math.isfinite(v) else None for v in np.asarray(values, dtype=float)]


@dataclass(frozen=True)
class CalibrationStop:
    """The step that reached a stop, and what was read there."""

    step: StepResult
    method: str
    phase: str
    stop: int
    reading: Reading

    @property
    def measured(self) -> np.ndarray:
        """The step's measured pose (the journal adds the kinematic Jacobian there)."""
        return self.step.measured

    def to_dict(self) -> dict:
        r = self.reading
        return {**self.step.to_dict(), "calibration": {
            "method": self.method, "phase": self.phase, "stop": self.stop,
            "command_strokes_m": self.step.target_strokes.tolist(),
            "strokes_m": r.strokes.tolist(), "stroke_error_m": r.stroke_error.tolist(),
            "external_pose": _finite_or_none(r.pose), "external_pose_error": _finite_or_none(r.pose_error)}}


class StopCounter:
    """Numbers one calibration's stops and makes their ``("record", stop)`` requests."""

    def __init__(self, method: str):
        self.method = method
        self.count = 0

    def record(self, step: StepResult, reading: Reading, phase: str) -> tuple:
        entry = CalibrationStop(step, self.method, phase, self.count, reading)
        self.count += 1
        return ("record", entry)
