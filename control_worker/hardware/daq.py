"""The DAQ interface the controller talks to.

A DAQ samples the LVDTs and load cells, sets the analog controllers'
set-points, switches hydraulic pressure and trips the e-stop. ``tick`` ends a
control period: a real DAQ waits for the next sample clock; the simulated one
advances its plant by the period (a virtual clock, as fast as the CPU allows).

A real DAQ is another implementation of :class:`Daq`, loaded by
:mod:`control_worker.hardware.factory` from the configuration's ``hardware``
section; ``docs/hardware.md`` is the contract it fills (units, timing, what
each call must do on a fault).
"""

from __future__ import annotations

from enum import Enum
from typing import Protocol, runtime_checkable


class Pressure(str, Enum):
    """Hydraulic supply state (§3.3.2: solenoid for low and high pressure)."""

    OFF = "off"
    LOW = "low"
    HIGH = "high"


@runtime_checkable
class Daq(Protocol):
    period_s: float

    def read_strokes(self) -> list[float]: ...       # m, six values
    def read_forces(self) -> list[float]: ...        # N, six values
    def read_servo_errors(self) -> list[float]: ...  # analog controllers' command − feedback, m
    def write_commands(self, strokes_m) -> None: ...
    def set_pressure(self, state: Pressure) -> None: ...
    @property
    def pressure(self) -> Pressure: ...
    def emergency_stop(self) -> None: ...
    def tick(self) -> float: ...                     # virtual clock: end the period; the next sample's time, s
    def advance_to(self, time_s: float) -> None: ... # real-time clock: the loop's time now, s
