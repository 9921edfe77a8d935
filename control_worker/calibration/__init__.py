"""Sensitivity-based external calibration of the initial actuator lengths (report §4.3-4.4).

``sensitivity`` holds the pure mathematics (stroke paths, Su and SU, Eqs. 4.18-4.29),
``procedure`` runs the stroke paths and the iterations on a :class:`StepRunner`
with an external pose measurement, ``verification`` the single-axis moves that
give the crosstalk (Table 4.7) and accuracy (Table 4.8) tables.
"""

from control_worker.calibration.sensitivity import CalibrationError

__all__ = ["CalibrationError"]
