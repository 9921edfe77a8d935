"""The simulated box as its own process, in real time, behind a plant link.

``python -m control_worker.simulation.plant_process --link NAME [--config FILE]``
creates the link block (see :mod:`control_worker.hardware.plant_link`) and runs
the plant at a fixed rate: apply the worker's latest commands and pressure
requests, advance the physics (catching up with the wall clock when the
process was descheduled: hydraulics do not pause), publish the readings. It
outlives any worker; SIGTERM stops it and unlinks the block.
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
from control_worker.hardware.plant_link import (_COMMAND, ATTACH_REQUEST, ATTACHED_AT, CODES, FAULT_CHANNEL,
                                                FAULT_SENSOR, FAULT_STALL, MAGIC, SENSOR_FAULTS, SIZE, STATES,
                                                VERSION, PlantLinkError, attach, plant_alive, read_consistent,
                                                write_locked)
from control_worker.processes import pid_alive
from control_worker.simulation.box import SimulatedBox
from control_worker.worker import realtime
from control_worker.worker.clock import RealtimeClock
from control_worker.worker.config import WorkerConfig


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


class Plant:
    def __init__(self, box: SimulatedBox, values: np.ndarray, rate_hz: float):
        self.box, self.values = box, values
        self.period_s = 1.0 / rate_hz
        self.time_s = 0.0
        self._pressure_requests = 0.0
        self._estops = 0.0
        self._faults = (0.0, 0.0, 0.0)
        self._attach_requests = 0.0
        values[ATTACHED_AT] = box.attach_events[-1].time_s if box.specimen_attached else -1.0
        self._fault_names = {code: name for name, code in SENSOR_FAULTS.items()}
        write_locked(values, 8, _COMMAND, box.actuators.commands)   # the DAC's power-up output
        self.publish()
        values[0] = MAGIC                       # ready: readings are valid from here on

    def publish(self) -> None:
        box = self.box
        reading = (box.read_strokes() + box.read_forces() + box.read_servo_errors()
                   + [CODES[box.pressure], self.time_s])
        write_locked(self.values, 24, slice(25, 45), reading)

    def step(self) -> None:
        values = self.values
        # A pressure request first, the e-stop after it: an e-stop that arrives in the same
        # tick as a pressure request wins, whichever of the two the worker wrote first.
        if values[16] != self._pressure_requests:
            self._pressure_requests = values[16]
            self.box.set_pressure(STATES[int(values[15])])
        if values[17] != self._estops:
            self._estops = values[17]
            self.box.set_pressure(Pressure.OFF)
        if values[ATTACH_REQUEST] != self._attach_requests:
            self._attach_requests = values[ATTACH_REQUEST]
            self._attach()
        faults = (values[FAULT_SENSOR], values[FAULT_CHANNEL], values[FAULT_STALL])
        if faults != self._faults:
            self._inject(faults)
        commands = read_consistent(values, 8, _COMMAND)
        if commands is not None:                # else the worker is mid-write: keep the last
            self.box.command(commands.tolist())
        self.box.advance(self.period_s)
        self.time_s += self.period_s
        values[3] += 1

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

    def run(self, clock: RealtimeClock, running) -> None:
        while running():
            tick_s = clock.wait()[0]
            for _ in range(200):                    # catch up after a stall, bounded
                self.step()
                if self.time_s + 0.5 * self.period_s > tick_s:
                    break
            self.publish()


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
    import subprocess

    command = [sys.executable, "-m", "control_worker.simulation.plant_process", "--link", link,
               "--rate", str(rate_hz)]
    if config_path:
        command += ["--config", config_path]
    process = subprocess.Popen(command, start_new_session=True, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"the plant process exited with status {process.returncode}")
        try:
            shm, values = attach(link)
        except Exception:  # noqa: BLE001 - not created or not ready yet
            time.sleep(0.05)
            continue
        ready = values[0] == MAGIC
        del values
        shm.close()
        if ready:
            return process.pid
        time.sleep(0.05)
    process.terminate()
    raise RuntimeError("the plant process did not become ready")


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
