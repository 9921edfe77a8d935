"""The link between the control worker and a plant running in its own process.

Real hydraulics outlive the controller software, so in real time the simulated
box runs as a separate process (``python -m control_worker.simulation.plant_process``)
and the worker reaches it only through this shared-memory block, as it would a
DAQ card. Killing the worker leaves the plant holding its last command.

The block is float64 values (integers stored exactly):

=====  ===========================================================
index  field
=====  ===========================================================
0      magic ``MAGIC``
1      layout version
2      plant pid
3      plant heartbeat (ticks run)
8      command sequence (odd while the worker writes)
9-14   actuator commands, m
15     pressure request code (0 off, 1 low, 2 high)
16     pressure request counter
17     e-stop counter
24     readings sequence (odd while the plant writes)
25-30  LVDT strokes, m
31-36  load cells, N
37-42  servo errors, m
43     pressure state code
44     plant time, s
=====  ===========================================================

Both directions are seqlocks: the writer makes its sequence odd, writes, makes
it even; the reader copies and retries if the sequence was odd or changed.
"""

from __future__ import annotations

import time
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from control_worker.hardware.daq import Pressure
from control_worker.processes import pid_alive

MAGIC = 7.0e15 + 31.0
VERSION = 1
SIZE = 64
CODES = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}
STATES = {code: state for state, code in CODES.items()}
_COMMAND, _READING = slice(9, 15), slice(25, 45)


class PlantLinkError(RuntimeError):
    """No plant, a dead plant, or a block that is not a plant link."""


def read_consistent(values: np.ndarray, seq_index: int, part: slice,
                    budget_s: float = 2e-4) -> np.ndarray | None:
    """Copy ``values[part]`` under the seqlock at ``seq_index``; None if the
    writer was mid-write for the whole ``budget_s`` (it was descheduled)."""
    deadline = time.perf_counter() + budget_s
    while True:
        before = values[seq_index]
        if before % 2 == 0:
            copy = values[part].copy()
            if values[seq_index] == before:
                return copy
        if time.perf_counter() > deadline:
            return None


def write_locked(values: np.ndarray, seq_index: int, part: slice, data) -> None:
    data = np.asarray(data, dtype=np.float64)          # convert outside the critical section
    values[seq_index] += 1
    values[part] = data
    values[seq_index] += 1


def attach(name: str, ready: bool = True) -> tuple[shared_memory.SharedMemory, np.ndarray]:
    """Attach to an existing block without letting the resource tracker unlink it.

    With ``ready`` the plant must have published its first readings.
    """
    try:
        shm = shared_memory.SharedMemory(name=name)
    except FileNotFoundError:
        raise PlantLinkError(f"no plant link {name!r}") from None
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 - see DESIGN §10
    if shm.size < SIZE * 8:
        shm.close()
        raise PlantLinkError(f"{name!r} is not a plant link")
    values = np.ndarray((SIZE,), dtype=np.float64, buffer=shm.buf)
    if values[1] != VERSION or (ready and values[0] != MAGIC):
        shm.close()
        raise PlantLinkError(f"{name!r} is not a version-{VERSION} plant link")
    return shm, values


def plant_alive(values: np.ndarray) -> bool:
    return pid_alive(int(values[2]))


class PlantDaq:
    """The :class:`~control_worker.hardware.daq.Daq` interface over a plant link.

    Readings are refreshed once per control period (:meth:`advance_to`), so one
    tick sees one consistent sample of every channel.
    """

    def __init__(self, name: str, rate_hz: float = 1000.0):
        self.name = name
        self.period_s = 1.0 / rate_hz
        self._shm, self._values = attach(name)
        if not plant_alive(self._values):
            self._shm.close()
            raise PlantLinkError(f"the plant behind {name!r} is not running")
        self._reading = read_consistent(self._values, 24, _READING, budget_s=1.0)
        if self._reading is None:
            raise PlantLinkError(f"no consistent reading from the plant behind {name!r}")
        self.stale_reads = 0
        self._stale_since = None

    def _refresh(self) -> None:
        """Take the newest consistent sample; keep the last one while the plant is
        mid-write, and fail only if it stays unreadable (a dead plant)."""
        reading = read_consistent(self._values, 24, _READING)
        if reading is not None:
            self._reading, self._stale_since = reading, None
            return
        self.stale_reads += 1
        now = time.monotonic()
        if self._stale_since is None:
            self._stale_since = now
        elif now - self._stale_since > 0.1 and not plant_alive(self._values):
            raise PlantLinkError("the plant process died")

    def read_strokes(self) -> list[float]:
        return self._reading[0:6].tolist()

    def read_forces(self) -> list[float]:
        return self._reading[6:12].tolist()

    def read_servo_errors(self) -> list[float]:
        return self._reading[12:18].tolist()

    @property
    def pressure(self) -> Pressure:
        return STATES[int(self._reading[18])]

    @property
    def plant_time_s(self) -> float:
        return float(self._reading[19])

    def write_commands(self, strokes_m) -> None:
        write_locked(self._values, 8, _COMMAND, strokes_m)

    def set_pressure(self, state: Pressure, timeout_s: float = 0.1) -> None:
        """Ask the plant to switch and wait (a few ms) until it reports the new state."""
        self._values[15] = CODES[Pressure(state)]
        self._values[16] += 1
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._refresh()
            if self.pressure is Pressure(state):
                return
            time.sleep(2e-4)
        raise PlantLinkError(f"the plant did not switch pressure to {Pressure(state).value}")

    def emergency_stop(self) -> None:
        self._values[17] += 1           # the plant drops pressure at its next tick

    def tick(self) -> float:
        self._refresh()
        return self.plant_time_s

    def advance_to(self, time_s: float) -> None:
        self._refresh()

    def close(self) -> None:
        self._values = None
        self._shm.close()
