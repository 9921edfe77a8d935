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
18     specimen attach request counter (simulated box only)
24     readings sequence (odd while the plant writes)
25-30  LVDT strokes, m
31-36  load cells, N
37-42  servo errors, m
43     pressure state code
44     plant time, s
48     injected sensor fault code (``SENSOR_FAULTS``: 0 none)
49     channel of the sensor fault (0-5 LVDTs, 6-11 load cells)
50     stalled actuator, index + 1 (0 none)
51     plant time the specimen was attached at, s (−1 while detached)
52     the plant's record of the truth: the station tick of its last step
53     the station tick the commands started moving at: the first tick whose
       command differs from the last tick's by more than 1e-9 m after at
       least 20 ticks without (−1 none yet)
54     the station tick the commands last changed at (−1 none yet)
55     the station tick the pressure went off at, by an e-stop or an off
       request (−1 never)
=====  ===========================================================

Indices 48-50 are written by a test (or an operator's drill) to inject faults
into the simulated box; the worker never writes them. Indices 52-55 are the
plant's own record of what happened when, for tests (:func:`read_truth`); a
one-box plant's station tick is its own tick count.

Both directions are seqlocks: the writer makes its sequence odd, writes, makes
it even; the reader copies and retries if the sequence was odd or changed.

A worker killed inside a write leaves the command's sequence odd: the plant
holds its last command, and the next worker to attach rewrites the block with
what the plant outputs and closes the sequence (:meth:`PlantDaq._open`).
A plant killed outside a write leaves a consistent block that no longer
changes: the worker takes a heartbeat that has not moved for
``PLANT_SILENT_S`` from a plant whose pid is gone for a dead plant.
"""

from __future__ import annotations

import time
from multiprocessing import resource_tracker, shared_memory

import numpy as np

from control_worker.hardware.daq import Pressure
from control_worker.processes import pid_alive

MAGIC = 7.0e15 + 31.0
VERSION = 2
SIZE = 64
SENSOR_FAULTS = {"none": 0, "nan": 1, "inf": 2, "frozen": 3}
FAULT_SENSOR, FAULT_CHANNEL, FAULT_STALL = 48, 49, 50
ATTACH_REQUEST, ATTACHED_AT = 18, 51
TRUTH_TICK, MOTION_STARTED_AT, COMMANDS_CHANGED_AT, PRESSURE_OFF_AT = 52, 53, 54, 55
PLANT_SILENT_S = 0.2       # a heartbeat still this long, and no plant pid: the plant died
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


def read_truth(name: str) -> dict[str, int | None]:
    """The plant's record of the truth behind link ``name`` (indices 52-55).

    Returns
    -------
    dict
        ``tick`` (the station tick of the plant's last step), ``motion_started_at``,
        ``commands_changed_at``, ``pressure_off_at`` (station ticks, None if not yet).
        The plant writes the three before the tick: they are at least as new as it.

    Raises
    ------
    PlantLinkError
        No ready plant link of that name.
    """
    shm, values = attach(name)
    tick = int(values[TRUTH_TICK])
    marks = values[MOTION_STARTED_AT:PRESSURE_OFF_AT + 1].tolist()
    del values
    shm.close()
    started, changed, off = (int(v) if v >= 0 else None for v in marks)
    return {"tick": tick, "motion_started_at": started, "commands_changed_at": changed, "pressure_off_at": off}


class PlantDaq:
    """The :class:`~control_worker.hardware.daq.Daq` interface over a plant link.

    Readings are refreshed once per control period (:meth:`advance_to`), so one
    tick sees one consistent sample of every channel. A dead plant makes every
    refresh raise :class:`PlantLinkError` (``lost``) until :meth:`reconnect`
    finds a plant running behind the name again.
    """

    def __init__(self, name: str, rate_hz: float = 1000.0):
        self.name = name
        self.period_s = 1.0 / rate_hz
        self.stale_reads = 0
        self.lost = False
        self._open(name)

    def _open(self, name: str) -> None:
        shm, values = attach(name)
        if not plant_alive(values):
            del values
            shm.close()
            raise PlantLinkError(f"the plant behind {name!r} is not running")
        reading = read_consistent(values, 24, _READING, budget_s=1.0)
        if reading is None:
            del values
            shm.close()
            raise PlantLinkError(f"no consistent reading from the plant behind {name!r}")
        self._shm, self._values, self._reading = shm, values, reading
        self._beat, self._beat_at = float(values[3]), time.monotonic()
        if values[8] % 2:
            self._close_torn_command(reading)

    def _close_torn_command(self, reading: np.ndarray) -> None:
        """The command block left mid-write (odd sequence) by a worker killed while writing it:
        the plant holds the last command it read, and would read none again (every later
        write would leave the sequence odd). The block becomes what the plant outputs now,
        strokes plus servo errors, the sequence made even: the box holds where it is. A
        channel that reads no number keeps its value in the block: each channel is written
        whole, so it is the dead worker's old or new command, both commands it sent."""
        held = reading[0:6] + reading[12:18]
        self._values[_COMMAND] = np.where(np.isfinite(held), held, self._values[_COMMAND])
        self._values[8] += 1

    def reconnect(self) -> None:
        """Attach to the plant now running behind the link (after one died).

        Raises
        ------
        PlantLinkError
            No live plant behind the name; the link stays lost.
        """
        old_shm = self._shm
        self._open(self.name)
        self.lost = False
        old_shm.close()

    def _refresh(self) -> None:
        """Take the newest consistent sample (keep the last one while the plant is
        mid-write); raise once the plant's heartbeat has stopped and its pid is gone."""
        values = self._values
        if self.lost:
            raise PlantLinkError(f"the plant behind {self.name!r} died; restart it, then fault_reset")
        reading = read_consistent(values, 24, _READING)
        if reading is not None:
            self._reading = reading
        else:
            self.stale_reads += 1
        now = time.monotonic()
        if values[3] != self._beat:
            self._beat, self._beat_at = float(values[3]), now
        elif now - self._beat_at > PLANT_SILENT_S and not plant_alive(values):
            self.lost = True
            raise PlantLinkError(f"the plant behind {self.name!r} died; restart it, then fault_reset")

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

    def read_commands(self) -> list[float] | None:
        """The command the plant holds now (what was written last), or None mid-write."""
        commands = read_consistent(self._values, 8, _COMMAND)
        return None if commands is None else commands.tolist()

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

    def attach_specimen(self, timeout_s: float = 0.1) -> float:
        """Ask the simulated plant to bolt its specimen on where the platform is
        now and wait (a few ms) until it has.

        Returns
        -------
        float
            The plant time of the attachment (s).

        Raises
        ------
        RuntimeError
            The specimen is already attached (nothing is asked).
        PlantLinkError
            The plant did not report the attachment within ``timeout_s``.
        """
        values = self._values
        if values[ATTACHED_AT] >= 0:
            raise RuntimeError(f"the specimen is already attached (at t = {values[ATTACHED_AT]:.3f} s)")
        values[ATTACH_REQUEST] += 1
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._refresh()
            if values[ATTACHED_AT] >= 0:
                return float(values[ATTACHED_AT])
            time.sleep(2e-4)
        raise PlantLinkError("the plant did not attach the specimen")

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
