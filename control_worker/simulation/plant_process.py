"""The simulated box as its own process, in real time, behind a plant link.

``python -m control_worker.simulation.plant_process --link NAME [--config FILE]``
creates the link block (see :mod:`control_worker.hardware.plant_link`) and runs
the plant at a fixed rate: apply the worker's latest commands and pressure
requests, advance the physics (catching up with the wall clock when the
process was descheduled: hydraulics do not pause), publish the readings. It
outlives any worker; SIGTERM stops it and unlinks the block.

What one box does with its link each tick is :class:`LinkedBox`, which the
station's plant (``simulation/station_plant.py``: every box of a station in
one process) runs for each of its boxes too. It also keeps the plant's record
of the truth in the link (indices 52-55, ``plant_link.read_truth``): the tick
of the last step, when the commands started moving and last changed, when the
pressure went off.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
import time
from multiprocessing import shared_memory

import numpy as np

from control_worker.hardware.daq import Pressure
from control_worker.hardware.plant_link import (_COMMAND, ATTACH_REQUEST, ATTACHED_AT, CODES, COMMANDS_CHANGED_AT,
                                                FAULT_CHANNEL, FAULT_SENSOR, FAULT_STALL, MAGIC,
                                                MOTION_STARTED_AT, PRESSURE_OFF_AT, SENSOR_FAULTS, SIZE,
                                                STATES, TRUTH_TICK, VERSION, PlantLinkError, attach,
                                                plant_alive, read_consistent, write_locked)
from control_worker.processes import pid_alive
from control_worker.simulation.box import SimulatedBox
from control_worker.worker import realtime
from control_worker.worker.clock import RealtimeClock
from control_worker.worker.config import WorkerConfig

QUIET_TICKS = 20            # this many ticks without a command change, then one: the motion's start
MOTION_THRESHOLD_M = 1e-9   # a command that moved less than this since the last tick did not move
CATCH_UP_TICKS = 200        # steps at most per clock tick after a stall


def create_link(name: str) -> tuple[shared_memory.SharedMemory, np.ndarray]:
    """Create the block, reclaiming one left by a dead plant."""
    try:
        shm = shared_memory.SharedMemory(name=name, create=True, size=SIZE * 8)
    except FileExistsError:
        old, values = attach(name, ready=False)
        alive = plant_alive(values)
        del values
        old.close()
        if alive:
            raise RuntimeError(f"a plant is already running behind {name!r}") from None
        old.unlink()
        shm = shared_memory.SharedMemory(name=name, create=True, size=SIZE * 8)
    values = np.ndarray((SIZE,), dtype=np.float64, buffer=shm.buf)
    values[:] = 0.0
    values[1], values[2] = VERSION, os.getpid()
    return shm, values


class LinkedBox:
    """One simulated box behind its plant link.

    Each tick :meth:`take_requests` applies what the link asks (a pressure
    request before the e-stop, the specimen's attachment, fault injection, the
    commands) and keeps the plant's record of the truth; the owner advances the
    box, then calls :meth:`finish`; :meth:`publish_at` writes the readings.

    Parameters
    ----------
    box : SimulatedBox
    values : ndarray
        The link block's values (:func:`create_link`).
    tick : int
        The station tick the plant starts at (0 for a one-box plant).
    """

    def __init__(self, box: SimulatedBox, values: np.ndarray, tick: int = 0):
        self.box, self.values = box, values
        self._pressure_requests = 0.0
        self._estops = 0.0
        self._faults = (0.0, 0.0, 0.0)
        self._attach_requests = 0.0
        values[ATTACHED_AT] = box.attach_events[-1].time_s if box.specimen_attached else -1.0
        self._fault_names = {code: name for name, code in SENSOR_FAULTS.items()}
        self._commands = list(box.actuators.commands)
        self._quiet_ticks = 0
        values[MOTION_STARTED_AT] = values[COMMANDS_CHANGED_AT] = values[PRESSURE_OFF_AT] = -1.0
        values[TRUTH_TICK] = tick
        write_locked(values, 8, _COMMAND, box.actuators.commands)   # the DAC's power-up output

    def publish_at(self, time_s: float) -> None:
        """The box's readings, its pressure and the plant time ``time_s`` into the link."""
        box = self.box
        reading = (box.read_strokes() + box.read_forces() + box.read_servo_errors()
                   + [CODES[box.pressure], time_s])
        write_locked(self.values, 24, slice(25, 45), reading)

    def take_requests(self, tick: int) -> None:
        """What the link asks, applied for the step of station tick ``tick``."""
        values, box = self.values, self.box
        pressure_on = box.pressure is not Pressure.OFF
        # A pressure request first, the e-stop after it: an e-stop that arrives in the same
        # tick as a pressure request wins, whichever of the two the worker wrote first.
        if values[16] != self._pressure_requests:
            self._pressure_requests = values[16]
            box.set_pressure(STATES[int(values[15])])
        if values[17] != self._estops:
            self._estops = values[17]
            box.set_pressure(Pressure.OFF)
        if pressure_on and box.pressure is Pressure.OFF:
            values[PRESSURE_OFF_AT] = tick
        if values[ATTACH_REQUEST] != self._attach_requests:
            self._attach_requests = values[ATTACH_REQUEST]
            self._attach()
        faults = (values[FAULT_SENSOR], values[FAULT_CHANNEL], values[FAULT_STALL])
        if faults != self._faults:
            self._inject(faults)
        commands = read_consistent(values, 8, _COMMAND)
        if commands is None:                    # the worker is mid-write: keep the last
            self._quiet_ticks += 1
        else:
            commands = commands.tolist()
            self._record_commands(commands, tick)
            box.command(commands)

    def _record_commands(self, commands: list[float], tick: int) -> None:
        """The truth's command marks: a change after ``QUIET_TICKS`` quiet ticks starts a motion."""
        moved = commands != self._commands and any(
            abs(a - b) > MOTION_THRESHOLD_M for a, b in zip(commands, self._commands))
        self._commands = commands
        if not moved:
            self._quiet_ticks += 1
            return
        if self._quiet_ticks >= QUIET_TICKS:
            self.values[MOTION_STARTED_AT] = tick
        self.values[COMMANDS_CHANGED_AT] = tick
        self._quiet_ticks = 0

    def finish(self, tick: int) -> None:
        """The step of station tick ``tick`` is done: the truth's tick, the heartbeat."""
        self.values[TRUTH_TICK] = tick
        self.values[3] += 1

    def _attach(self) -> None:
        """Bolt the specimen on (the worker's request) and publish when; a
        second request is reported on stderr and ignored."""
        try:
            self.values[ATTACHED_AT] = self.box.attach_specimen().time_s
        except RuntimeError as exc:
            print(f"plant: attach ignored: {exc}", file=sys.stderr)

    def _inject(self, faults: tuple[float, float, float]) -> None:
        """Apply the fault-injection fields of the link (a test's request); an
        invalid request is reported on stderr and ignored."""
        self._faults = faults
        sensor, channel, stall = (int(v) for v in faults)
        try:
            self.box.inject_sensor_fault(self._fault_names.get(sensor, f"code {sensor}"), channel)
            self.box.stall_actuator(stall - 1 if stall > 0 else None)
        except ValueError as exc:
            print(f"plant: fault injection ignored: {exc}", file=sys.stderr)


class Plant(LinkedBox):
    """One box behind one link at a fixed rate (the plant process): its tick is
    the link's requests, the box's own tick, the truth."""

    def __init__(self, box: SimulatedBox, values: np.ndarray, rate_hz: float):
        super().__init__(box, values)
        self.period_s = 1.0 / rate_hz
        self.time_s = 0.0
        self.tick = 0
        self.publish()
        values[0] = MAGIC                       # ready: readings are valid from here on

    def publish(self) -> None:
        self.publish_at(self.time_s)

    def step(self) -> None:
        tick = self.tick + 1
        self.take_requests(tick)
        self.box.advance(self.period_s)
        self.time_s += self.period_s
        self.tick = tick
        self.finish(tick)

    def run(self, clock: RealtimeClock, running) -> None:
        run_in_real_time(self, clock, running)


def run_in_real_time(plant, clock: RealtimeClock, running) -> None:
    """Step ``plant`` (its ``step``, ``publish``, ``time_s``, ``period_s``) at
    ``clock``'s ticks while ``running()``: up to the tick nearest the clock's
    time, so its step k is the clock's tick k, catching up after a stall (the
    hydraulics do not pause) by at most ``CATCH_UP_TICKS`` steps a tick."""
    while running():
        tick_s = clock.wait()[0]
        for _ in range(CATCH_UP_TICKS):
            if plant.time_s + 0.5 * plant.period_s > tick_s:
                break
            plant.step()
        plant.publish()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m control_worker.simulation.plant_process")
    parser.add_argument("--link", required=True, help="plant-link shared-memory name")
    parser.add_argument("--config", help="worker configuration JSON (its simulated 'hardware' is used)")
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--rt-priority", type=int, default=40,
                        help="SCHED_FIFO priority, below the worker's (0 for none)")
    parser.add_argument("--cpu", type=int, default=0, help="CPU to pin to (default 0: not the worker's)")
    args = parser.parse_args(argv)
    try:
        hardware = WorkerConfig.load(args.config).hardware
        if hardware.kind != "simulated":
            raise ValueError(f"the configuration's hardware is {hardware.kind!r}, not a simulated box")
        box = SimulatedBox(hardware)
        shm, values = create_link(args.link)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"plant: error: {exc}", file=sys.stderr)
        return 2
    state = {"running": True}
    signal.signal(signal.SIGTERM, lambda *_: state.update(running=False))
    signal.signal(signal.SIGINT, lambda *_: state.update(running=False))
    plant = Plant(box, values, args.rate)
    realtime.apply(args.rt_priority, args.cpu)
    gc.freeze()
    gc.disable()                    # the plant's per-tick garbage has no cycles
    try:
        plant.run(RealtimeClock(args.rate), lambda: state["running"])
    finally:
        values[2] = 0
        shm.unlink()                    # first: closing needs every view released
        del plant, values
        shm.close()
    return 0


def spawn(link: str, config_path: str | None, rate_hz: float, timeout_s: float = 10.0) -> int:
    """Start a detached plant process (its own session: it outlives the worker); wait until ready."""
    command = [sys.executable, "-m", "control_worker.simulation.plant_process", "--link", link,
               "--rate", str(rate_hz)]
    if config_path:
        command += ["--config", config_path]
    return start_detached(command, [link], timeout_s)


def start_detached(command: list[str], links: list[str], timeout_s: float) -> int:
    """Start the plant process ``command`` in its own session (it outlives the
    worker) and wait until it has made every one of ``links`` ready; its pid."""
    import subprocess

    process = subprocess.Popen(command, start_new_session=True, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    pending = list(links)
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the plant process exited with status {process.returncode}")
        pending = [link for link in pending if not _ready(link, process.pid)]
        if not pending:
            return process.pid
        time.sleep(0.05)
    process.terminate()
    raise RuntimeError(f"the plant process did not make {', '.join(pending)} ready")


def _ready(link: str, pid: int) -> bool:
    """Process ``pid`` runs behind ``link`` and has published its first readings."""
    try:
        shm, values = attach(link)
    except Exception:  # noqa: BLE001 - not created or not ready yet
        return False
    ready = values[0] == MAGIC and int(values[2]) == pid
    del values
    shm.close()
    return ready


def stop(link: str, timeout_s: float = 5.0) -> None:
    """SIGTERM the plant behind ``link`` (it unlinks its block) and wait for it to go."""
    try:
        shm, values = attach(link, ready=False)
    except PlantLinkError:
        return
    pid = int(values[2])
    del values
    shm.close()
    if pid <= 0:
        return
    try:
        os.kill(pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + timeout_s
    while pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)


if __name__ == "__main__":
    sys.exit(main())
