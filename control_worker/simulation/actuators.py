"""Six servo-hydraulic actuators under their analog proportional loops.

The physics is in ``simulation/hydraulics.py`` (the reference) and its
compiled twin ``_kernels.HydraulicsCore``; :class:`ActuatorBank` sets them up
from an :class:`ActuatorModel` and the box's ratings, and keeps the mass and
specimen-stiffness matrices that couple the six (:meth:`ActuatorBank.set_dynamics`).
"""

from __future__ import annotations

import numpy as np

from control_worker.compiled import kernel
from control_worker.hardware.daq import Pressure
from control_worker.simulation.config import ActuatorModel
from control_worker.simulation.hydraulics import (PRESSURE_HIGH, PRESSURE_LOW, PRESSURE_OFF,
                                                  HydraulicsReference, substeps_for)

_PRESSURE_CODE = {Pressure.OFF: PRESSURE_OFF, Pressure.LOW: PRESSURE_LOW, Pressure.HIGH: PRESSURE_HIGH}


class ActuatorBank:
    """DAC, analog P loop, valve, oil column and piston for the six actuators.

    Parameters
    ----------
    model : ActuatorModel
        Gains and hydraulic parameters.
    rated_force_n, stroke_limit_m : sequences of 6 floats
        Actuator ratings (the stall force is ``model.stall_force_factor`` times
        the rating) and stroke ranges (±, also the DAC's and the end stops').
    readings_m : sequence of 6 floats
        What the LVDTs read at power-up.
    lvdt_gains : sequence of 6 floats, optional
        Relative LVDT gain errors g: a piston at x reads (1 + g)·x.
    """

    def __init__(self, model: ActuatorModel, rated_force_n, stroke_limit_m, readings_m,
                 lvdt_gains=(0.0,) * 6):
        self.model = m = model
        self._scale = [1.0 + float(g) for g in lvdt_gains]
        self.area_m2 = [m.stall_force_factor * float(f) / m.supply_pressure_pa for f in rated_force_n]
        half = [float(h) for h in stroke_limit_m]
        dead = [m.dead_volume_ratio * a * h for a, h in zip(self.area_m2, half)]
        self.oil_stiffness_n_m = [m.bulk_modulus_pa * a * a * 2.0 / (d + a * h)
                                  for a, h, d in zip(self.area_m2, half, dead)]
        stiffest = [m.bulk_modulus_pa * a * a * (1.0 / d + 1.0 / (d + 2.0 * a * h))
                    for a, h, d in zip(self.area_m2, half, dead)]
        self._stiffest_oil = stiffest
        core = kernel("HydraulicsCore") or HydraulicsReference
        self._core = core(
            self.area_m2, half, dead, [a * m.max_speed_m_s for a in self.area_m2],
            [m.leakage_m_s_per_n * a * a for a in self.area_m2], list(m.null_offset), self._scale,
            [2.0 * h / 2 ** m.dac_bits for h in half], float(m.proportional_gain_per_m),
            float(m.supply_pressure_pa), float(m.bulk_modulus_pa), float(m.seal_damping_n_s_per_m),
            float(m.piston_mass_kg), float(m.low_pressure_ratio), float(m.spool_time_constant_s))
        self._core.set_state([r / k for r, k in zip(readings_m, self._scale)], [0.0] * 6)
        self.pressure = Pressure.OFF
        self._substeps: dict[float, int] = {}
        self.set_dynamics(np.eye(6) / m.piston_mass_kg, np.zeros((6, 6)))

    # ---- set-up -----------------------------------------------------------------------
    def set_dynamics(self, inverse_mass: np.ndarray, stiffness: np.ndarray) -> None:
        """The coupling matrices (``hydraulics.reflected``): M⁻¹ and the specimen's K."""
        self._inverse_mass, self._stiffness = np.asarray(inverse_mass), np.asarray(stiffness)
        self._core.set_dynamics(self._inverse_mass.ravel().tolist(), self._stiffness.ravel().tolist())
        self._substeps.clear()

    def substeps(self, dt: float) -> int:
        """Substeps per tick of ``dt`` s (``hydraulics.substeps_for``)."""
        n = self._substeps.get(dt)
        if n is None:
            n = self._substeps[dt] = substeps_for(dt, self._inverse_mass, self._stiffness, self._stiffest_oil)
        return n

    def set_pressure(self, state: Pressure) -> None:
        self.pressure = Pressure(state)

    # ---- the DAQ's view ------------------------------------------------------------------
    @property
    def commands(self) -> list[float]:
        """The DAC's outputs (m): the last set-points, clipped and quantised."""
        return self._core.commands

    @commands.setter
    def commands(self, strokes_m) -> None:
        self._core.write_commands(strokes_m)

    @property
    def strokes(self) -> list[float]:
        """What the LVDTs see (m): (1 + g)·x."""
        return [x * k for x, k in zip(self._core.strokes, self._scale)]

    @property
    def piston_strokes(self) -> list[float]:
        """True piston strokes x (m)."""
        return self._core.strokes

    @property
    def valve(self) -> list[float]:
        """What each analog loop asks of its valve now (−1..1)."""
        return self._core.valves

    @property
    def spool(self) -> list[float]:
        return self._core.spools

    @property
    def load_pressures_pa(self) -> list[float]:
        return self._core.pressures

    @property
    def velocities_m_s(self) -> list[float]:
        return self._core.velocities

    @property
    def oil_delivered_m3(self) -> list[float]:
        """Oil each valve has delivered since power-up, ∫Q dt (m³)."""
        return self._core.oil_delivered

    def rod_forces(self) -> list[float]:
        """What the in-line load cells carry (N, + pushing the platform)."""
        return self._core.rod_forces()

    # ---- one tick -------------------------------------------------------------------------
    def advance(self, dt: float, forces_n, stalled: int | None = None) -> None:
        """Integrate one tick against the reaction ``forces_n`` (N) of the tick's start."""
        self._core.advance(forces_n, _PRESSURE_CODE[self.pressure], dt, self.substeps(dt),
                           -1 if stalled is None else stalled)

