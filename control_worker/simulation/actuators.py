"""Six servo-hydraulic actuators under their analog proportional loops.

State per actuator: true stroke (m) and servo-valve spool opening (−1..1).
Integrated with explicit Euler at the simulation tick; the model is written on
plain floats because it runs every millisecond (see ``ActuatorModel``), and
:func:`advance_reference` has a compiled twin, ``_kernels.actuators_advance``.
"""

from __future__ import annotations

import math

from control_worker.compiled import kernel
from control_worker.hardware.daq import Pressure
from control_worker.simulation.config import ActuatorModel


def valve_opening(kp: float, command: float, stroke: float, null: float) -> float:
    """What an analog loop asks of its valve: Kp·(command − stroke) + null,
    clipped to ±1; closed (0) if that is not a number."""
    valve = kp * (command - stroke) + null
    return max(-1.0, min(1.0, valve)) if valve == valve else 0.0


def advance_reference(commands, strokes, spools, null_offsets, forces, stalls,
                      kp: float, alpha: float, ratio: float, gain_dt: float, leak_dt: float):
    """One tick with pressure on: (valve openings, spools, strokes), new lists.

    The analog loop asks :func:`valve_opening` of its valve, the spool
    lags it with ``alpha`` = dt/τ, and the piston moves by the orifice flow,
    which falls with the share of the supply pressure the load takes, less the
    force-driven leakage (the residual stroke error of Fig. 5.4).
    """
    sqrt = math.sqrt
    valves, new_spools, new_strokes = [], [], []
    for c, stroke, spool, n, force, stall in zip(commands, strokes, spools, null_offsets, forces, stalls):
        valve = valve_opening(kp, c, stroke, n)
        spool += alpha * (valve - spool)
        # Flow falls with the pressure the load takes from the supply (orifice law).
        drop = 1.0 - force / (stall * ratio) if spool >= 0.0 else 1.0 + force / (stall * ratio)
        valves.append(valve)
        new_spools.append(spool)
        new_strokes.append(stroke + gain_dt * spool * sqrt(drop if drop > 0.0 else 0.0) - leak_dt * force)
    return valves, new_spools, new_strokes


class ActuatorBank:
    """Analog P loop + valve + piston for the six actuators.

    Parameters
    ----------
    model : ActuatorModel
        Gains and hydraulic parameters.
    rated_force_n : sequence of 6 floats
        Actuator ratings; the stall force is ``model.stall_force_factor`` times this.
    strokes_m : sequence of 6 floats
        Initial true strokes.
    """

    def __init__(self, model: ActuatorModel, rated_force_n, strokes_m):
        self.model = model
        self.strokes = [float(s) for s in strokes_m]
        self.commands = [0.0] * 6     # the DAC outputs 0 V at power-up
        self.spool = [0.0] * 6
        self.valve = [0.0] * 6
        self._stall = [model.stall_force_factor * float(f) for f in rated_force_n]
        self.pressure = Pressure.OFF
        self._kp = float(model.proportional_gain_per_m)
        self._null = [float(v) for v in model.null_offset]
        self._advance = kernel("actuators_advance") or advance_reference

    def set_pressure(self, state: Pressure) -> None:
        self.pressure = Pressure(state)

    def valve_openings(self) -> list[float]:
        """What each analog loop asks of its valve now (:func:`valve_opening`)."""
        return [valve_opening(self._kp, c, s, n) for c, s, n in zip(self.commands, self.strokes, self._null)]

    def advance(self, dt: float, forces_n) -> None:
        """Integrate one tick with the current commands and reaction forces."""
        m = self.model
        if self.pressure is Pressure.OFF:
            # Valves starved of oil: pistons are locked, the spool follows the drive.
            self.valve = self.valve_openings()
            self.spool = list(self.valve)
            return
        ratio = 1.0 if self.pressure is Pressure.HIGH else m.low_pressure_ratio
        self.valve, self.spool, self.strokes = self._advance(
            self.commands, self.strokes, self.spool, self._null, forces_n, self._stall,
            self._kp, min(1.0, dt / m.spool_time_constant_s), ratio,
            m.max_speed_m_s * math.sqrt(ratio) * dt, m.leakage_m_s_per_n * dt)
