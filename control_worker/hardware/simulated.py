"""The simulated box behind the DAQ interface."""

from __future__ import annotations

from control_worker.hardware.daq import Pressure
from control_worker.simulation.box import SimulatedBox


class SimulatedDaq:
    """The simulated box behind the DAQ interface, on a virtual clock.

    Parameters
    ----------
    box : SimulatedBox
    rate_hz : float
        Sample and control rate (the original ran its servo loop at 1 kHz).
    """

    def __init__(self, box: SimulatedBox, rate_hz: float = 1000.0):
        if not rate_hz > 0:
            raise ValueError("rate must be positive")
        self.box = box
        self.period_s = 1.0 / rate_hz
        self.time_s = 0.0
        self._estop_this_period = False

    def read_strokes(self) -> list[float]:
        return self.box.read_strokes()

    def read_forces(self) -> list[float]:
        return self.box.read_forces()

    def read_servo_errors(self) -> list[float]:
        return self.box.read_servo_errors()

    def read_commands(self) -> list[float]:
        """The command the box's DACs hold now."""
        return list(map(float, self.box.actuators.commands))

    def write_commands(self, strokes_m) -> None:
        self.box.command(strokes_m)

    def set_pressure(self, state: Pressure) -> None:
        """Switch pressure; a rise asked in the period of an e-stop is ignored (the
        e-stop of a period wins over any pressure request of the same period, as in
        the plant process)."""
        if self._estop_this_period and Pressure(state) is not Pressure.OFF:
            return
        self.box.set_pressure(state)

    @property
    def pressure(self) -> Pressure:
        return self.box.pressure

    def attach_specimen(self) -> float:
        """Bolt the simulated specimen on where the platform is now (its zero);
        returns the plant time of the attachment (s). RuntimeError if it is
        already attached."""
        return self.box.attach_specimen().time_s

    def emergency_stop(self) -> None:
        self._estop_this_period = True
        self.box.set_pressure(Pressure.OFF)

    def tick(self) -> float:
        self._estop_this_period = False
        self.box.advance(self.period_s)
        self.time_s += self.period_s
        return self.time_s

    def advance_to(self, time_s: float, max_ticks: int = 200) -> None:
        """Real-time use in this process: the plant catches up with the wall clock
        in ticks of one period (hydraulics do not pause when the controller is
        late), at most ``max_ticks`` at once."""
        for _ in range(max_ticks):
            if self.time_s + 0.5 * self.period_s > time_s:
                return
            self.tick()
