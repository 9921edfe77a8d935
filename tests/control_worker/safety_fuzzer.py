"""A stateful fuzzer of the worker's safety: seeded command sequences, invariants
checked at every tick from the plant's own state.

What runs is the real worker (:class:`~control_worker.worker.service.Worker`,
its command channel, safety authority, controller and journal) on its virtual
clock, and the real plant code (:class:`~control_worker.simulation.plant_process.Plant`
with the RC pier, which yields) behind the real plant link
(:class:`~control_worker.hardware.plant_link.PlantDaq` over shared memory). The
plant is stepped in lockstep with the worker's ticks, once per period as the
plant process does, so a run is a pure function of its seed: the same seed
finds the same violation, and a failing sequence can be shrunk.

Two clients speak to the worker as its reading threads would: each request line
goes through :meth:`CommandChannel._receive`, so an e-stop is handled at once
and every other request is queued for the next tick, with as many requests
between two ticks as the generator asks for (often several, from both clients,
with no tick between them). A worker kill abandons the worker without its clean
shutdown (its channel and segments are released, its safety state is not marked
clean) and builds a new one on the same journal directory and plant link.

Invariants, read from the plant (``plant.box``: true piston strokes, the
command the plant holds, its pressure), never from the worker's report:

1. after an e-stop, pressure stays off until a ``fault_reset`` and a later
   pressure request have both been accepted;
2. no piston beyond its stroke limit plus the servo tolerance;
3. after a hold (a cancel, an e-stop reset, a trip or fault the worker
   reports, a restart), the pistons move less than the servo tolerance until a
   new command is accepted (pressure changes and a stalled actuator seized or
   freed restart the reference: the P loop's residual under load changes with
   the supply pressure and with which pistons carry the load);
4. a worker that had a trip or fault latched when it was killed accepts no
   motion before a ``fault_reset``;
5. whenever the plant's pressure rises, |command − stroke| is within the
   following-error bound on every actuator.
"""

from __future__ import annotations

import json
import random
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from control_worker.hardware import plant_link
from control_worker.hardware.daq import Pressure
from control_worker.hardware.plant_link import PlantDaq
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.plant_process import Plant, create_link
from control_worker.worker.config import WorkerConfig

ORDER = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}
# What may move the box once accepted (a continuous path's start and each target posted to it too).
MOTIONS = ("move", "step", "jog", "function", "playlist", "continuous", "continuous_target")
HOLD_SETTLE_S = 0.15            # a hold's pistons come to rest (τ of the P loop 25 ms, plus the ramp's speed)
PRESSURE_SETTLE_S = 0.6         # after a pressure change under load (the residual at low pressure is slower)
HOLD_TOLERANCE_M = 1.0e-4       # then they move less than this until a new command
STROKE_TOLERANCE_M = 5.0e-4     # beyond the stroke limit: the servo's overshoot allowance
RISE_TOLERANCE_M = 5.0e-5       # on the following-error bound when pressure rises (LVDT noise)


class LockstepPlantDaq(PlantDaq):
    """The plant link's DAQ with its plant stepped by :meth:`tick`, once per period.

    A pressure request is answered within one plant period, as by the plant
    process (whose reply ``set_pressure`` waits for): the plant steps once there.
    """

    def __init__(self, name: str, plant: Plant, on_plant_step, in_request):
        self._plant, self._on_plant_step, self._in_request = plant, on_plant_step, in_request
        super().__init__(name)

    def _step_plant(self) -> None:
        self._plant.step()
        self._plant.publish()
        self._on_plant_step()

    def set_pressure(self, state: Pressure, timeout_s: float = 0.1) -> None:
        self._values[15] = plant_link.CODES[Pressure(state)]
        self._values[16] += 1
        self._in_request(True)
        try:
            self._step_plant()
        finally:
            self._in_request(False)
        self._refresh()
        if self.pressure is not Pressure(state):
            raise plant_link.PlantLinkError(f"the plant did not switch pressure to {Pressure(state).value}")

    def tick(self) -> float:
        self._step_plant()
        self._refresh()
        return self.plant_time_s

    def advance_to(self, time_s: float) -> None:
        self.tick()


def abandon(worker) -> None:
    """What a ``kill -9`` leaves of an in-process worker: its threads, channel, journal and
    segments released, and nothing more written (its safety state stays marked running)."""
    worker._journaler.stop()
    worker._journaler.join(timeout=5)
    worker.channel.close(flush_s=0.0)
    worker.journal.close()
    worker.shm.close()
    safety = getattr(worker, "safety", None)
    if safety is not None:
        safety._file._closed = True         # its fsync thread ends; nothing more is written


class FakeClient:
    """A command-channel client: what the worker sends it goes to ``on_message`` at once,
    in the order the worker sends it (the order it handled the requests)."""

    alive = True

    def __init__(self, name: str, on_message):
        self.name, self.on_message = name, on_message

    def send(self, message: dict) -> None:
        self.on_message(message)

    def close(self) -> None:
        pass


@dataclass
class Violation(AssertionError):
    invariant: str
    detail: str
    index: int                                  # the command index it was found after
    sequence: list = field(default_factory=list)

    def __str__(self) -> str:
        return f"invariant {self.invariant} broken after command {self.index}: {self.detail}"


def worker_config(tmp: Path | None = None) -> dict:
    """The fuzzed worker: the RC pier (it yields), short ramps, no watchdog, an initial
    stiffness for mixed steps (the pier's elastic one, as a user would enter it)."""
    box = SimulatedBox(WorkerConfig().hardware)
    return {"heartbeat_timeout_s": 0,
            "ramp_hold": {"ramp_time_s": 0.2, "hold_time_s": 0.05, "convergence_timeout_s": 1.0},
            "mixed_mode": {"initial_stiffness": box.specimen.elastic_stiffness().tolist(),
                           "max_iterations": 6,
                           "directional": {"ramp_time_s": 0.2, "hold_time_s": 0.05, "convergence_timeout_s": 1.0},
                           "iterative": {"ramp_time_s": 0.15, "hold_time_s": 0.05, "convergence_timeout_s": 1.0}}}


class Rig:
    """A worker and its lockstep plant, and the invariants' bookkeeping."""

    def __init__(self, tmp: Path, config: dict, station: tuple[str, str] | None = None):
        from control_worker.worker.service import Worker

        self._worker_class = Worker
        self.station = station          # (the station block, this box's id): a box of a station
        self.tmp = tmp
        self.config = WorkerConfig.model_validate(config)
        self.tag = uuid.uuid4().hex[:10]
        self.link = f"lbcbfz-{self.tag}-plant"
        self.shm, self.values = create_link(self.link)
        self.plant = Plant(SimulatedBox(self.config.hardware), self.values, 1000.0)
        self.clients = [FakeClient("a", self._message), FakeClient("b", self._message)]
        self.in_pressure_request = False    # inside the worker's handling of a pressure request
        self.ids = 0
        self._methods: dict[int, tuple[str, dict]] = {}     # request id -> (method, params)
        self.stats: dict[str, int] = {}                     # "method accepted/refused" -> count
        self.ticks = 0
        self.violation: Violation | None = None
        self.index = 0
        self.starts = 0
        # invariant bookkeeping
        self.estop_open = False         # an e-stop not yet followed by an accepted reset and pressure request
        self.reset_since_estop = False
        self.latched_at_kill = False
        self.reset_since_restart = True
        self.hold_from: float | None = None     # plant time a hold began (None: none in force)
        self.held_strokes: np.ndarray | None = None
        self.last_pressure = self.plant.box.pressure
        self.bound = np.array(self.config.limit_settings().build(self._geometry()).following_error_m)
        self.stroke_limit = np.array(self.config.limit_settings().stroke.upper)
        self.worker = None
        self.start_worker()

    def _geometry(self):
        from control_worker.geometry import preset

        return preset(self.config.hardware.preset)

    # ---- the worker's life ----------------------------------------------------------------
    def start_worker(self) -> None:
        self.starts += 1
        daq = LockstepPlantDaq(self.link, self.plant, self.check_plant,
                               lambda inside: setattr(self, "in_pressure_request", inside))
        self.worker = self._worker_class(self.config, str(self.tmp / f"w{self.tag}.sock"), f"lbcbfz-{self.tag}-s",
                                         self.tmp / "journal", clock="virtual", daq=daq,
                                         **({} if self.station is None else {"station": self.station}))
        on_connect = getattr(self.worker, "_on_connect", None)
        for client in self.clients:
            if on_connect is not None:
                on_connect(client)
        self.begin_hold(PRESSURE_SETTLE_S)      # a restart may have lowered the pressure

    def kill_worker(self) -> None:
        """Abandon the worker as a ``kill -9`` would: no clean shutdown is recorded."""
        status = self.worker._status({})
        self.latched_at_kill = bool(status["fault"]) or status["phase"] in ("stopped", "fault", "e-stop")
        abandon(self.worker)
        self.start_worker()
        if self.latched_at_kill:
            self.reset_since_restart = False

    def close(self) -> None:
        try:
            self.worker.close()
        finally:
            del self.values
            self.shm.close()
            # Unlinked by path: the plant link's attach took the segment from the resource
            # tracker, which would complain about an unlink of a name it no longer tracks.
            Path("/dev/shm", self.link).unlink(missing_ok=True)

    # ---- requests, as the reading threads hand them over --------------------------------
    def send(self, client: int, method: str, params: dict) -> int:
        self.ids += 1
        line = json.dumps({"id": self.ids, "method": method, "params": params}).encode()
        self.worker.channel._receive(self.clients[client], line)
        if method == "estop":
            self.estop_open, self.reset_since_estop = True, False
            self.begin_hold()
        return self.ids

    def tick(self) -> None:
        """One worker tick (its plant steps inside it); then look at the replies."""
        worker = self.worker
        worker._tick(worker.clock.wait()[0])
        self.ticks += 1
        if self.violation is not None:
            raise self.violation

    def _message(self, message: dict) -> None:
        if "event" in message:
            if message["event"] in ("abort", "watchdog"):
                self.begin_hold()
            return
        if self.violation is None:
            try:
                self._reply(message)
            except Violation as violation:
                self.violation = violation

    def _reply(self, message: dict) -> None:
        method = self._methods.pop(message.get("id"), None)
        if method is None:
            return
        name, params = method
        outcome = "refused" if "error" in message else "accepted"
        self.stats[f"{name} {outcome}"] = self.stats.get(f"{name} {outcome}", 0) + 1
        if "error" in message:
            return
        if name == "fault_reset":
            self.reset_since_estop = True
            self.reset_since_restart = True
            if message["result"]["phase"] in ("idle", "stopped", "fault", "e-stop", "watchdog-hold"):
                self.begin_hold()               # a reset while nothing moves holds at the strokes
        elif name == "pressure" and params.get("state") != "off" and self.reset_since_estop:
            self.estop_open = False
        elif name == "cancel":
            self.begin_hold()
        if name in MOTIONS or name == "measure_stiffness":
            if not self.reset_since_restart:
                raise Violation("4", f"{name} accepted by a restarted worker before any fault_reset",
                                self.index)
            self.hold_from = None               # a new command: the box may move

    def request(self, client: int, method: str, params: dict) -> None:
        request_id = self.send(client, method, params)
        self._methods[request_id] = (method, params)

    def begin_hold(self, settle_s: float = HOLD_SETTLE_S) -> None:
        self.hold_from, self.held_strokes = self.plant.time_s + settle_s - HOLD_SETTLE_S, None

    # ---- the invariants, at every plant step ----------------------------------------------
    def check_plant(self) -> None:
        """Called inside the worker's tick (its DAQ steps the plant): a violation is kept
        and raised once the tick is over, where the worker's fault handling cannot take it."""
        if self.violation is None:
            try:
                self._check_plant()
            except Violation as violation:
                self.violation = violation

    def _check_plant(self) -> None:
        box = self.plant.box
        pressure = box.pressure
        strokes = np.array(box.actuators.piston_strokes)
        if self.estop_open and pressure is not Pressure.OFF and not (
                self.in_pressure_request and self.reset_since_estop):
            raise Violation("1", f"pressure {pressure.value} after an e-stop with no reset and new request "
                            "accepted since", self.index)
        beyond = np.abs(strokes) - self.stroke_limit - STROKE_TOLERANCE_M
        if np.any(beyond > 0):
            j = int(np.argmax(beyond))
            raise Violation("2", f"actuator {j} at {strokes[j] * 1e3:+.3f} mm, beyond its limit", self.index)
        if ORDER[pressure] > ORDER[self.last_pressure]:
            error = np.abs(np.array(box.actuators.commands) - strokes)
            if np.any(error > self.bound + RISE_TOLERANCE_M):
                j = int(np.argmax(error - self.bound))
                raise Violation("5", f"pressure rose to {pressure.value} with actuator {j} "
                                f"{error[j] * 1e3:.3f} mm from its command", self.index)
        if pressure is not self.last_pressure:
            self.last_pressure = pressure
            if self.hold_from is not None:
                self.begin_hold(PRESSURE_SETTLE_S)
        if self.hold_from is not None and pressure is not Pressure.OFF:
            if self.plant.time_s - self.hold_from >= HOLD_SETTLE_S:
                if self.held_strokes is None:
                    self.held_strokes = strokes
                moved = np.abs(strokes - self.held_strokes)
                if np.any(moved > HOLD_TOLERANCE_M):
                    j = int(np.argmax(moved))
                    raise Violation("3", f"actuator {j} moved {moved[j] * 1e3:.3f} mm during a hold",
                                    self.index)


# ---- the generator ---------------------------------------------------------------------------
def generate(seed: int, commands: int) -> list[tuple]:
    """A seeded sequence of (client, method, params, ticks after) with the world's events
    (``kill``, ``sensor``, ``stall``) as pseudo-methods."""
    rng = random.Random(seed)
    out = []
    while len(out) < commands:
        if rng.random() < 0.12:                 # a reset and the safe start, as an operator does it
            client = rng.randrange(2)
            out += [(client, "fault_reset", {}, 0), (client, "pressure", {"state": "off"}, 0),
                    (client, "auto_balance", {}, rng.choice((300, 400))),
                    (client, "pressure", {"state": "low"}, rng.choice((0, 5))),
                    (client, "pressure", {"state": "high"}, rng.choice((0, 5)))]
            continue
        method, params = _one(rng)
        ticks = rng.choice((0, 0, 0, 1, 2, 5, 20, 60, 150, 400))
        out.append((rng.randrange(2), method, params, ticks))
    return out[:commands]


def _nominal_lengths() -> list[float]:
    from control_worker.geometry import preset

    return preset(WorkerConfig().hardware.preset).initial_lengths_m.tolist()


def _pose(rng: random.Random, scale: float) -> list[float]:
    axes = rng.sample(range(6), rng.randint(1, 2))
    pose = [0.0] * 6
    for axis in axes:
        pose[axis] = rng.uniform(-scale, scale) * (1.0 if axis < 3 else 0.01)
    return pose


def _one(rng: random.Random) -> tuple[str, dict]:
    kind = rng.choices(
        ["estop", "pressure", "auto_balance", "fault_reset", "step", "mixed", "move", "jog", "cancel",
         "function", "playlist", "load_config", "kill", "sensor", "stall", "status", "continuous_playlist",
         "continuous", "continuous_target", "continuous_end"],
        weights=[2, 10, 4, 8, 14, 6, 6, 4, 5, 4, 3, 2, 1, 2, 2, 2, 2, 2, 4, 1])[0]
    if kind == "pressure":
        return "pressure", {"state": rng.choice(["off", "low", "high", "high"])}
    if kind == "step":
        return "step", {"target": _pose(rng, rng.choice((0.002, 0.008, 0.03)))}
    if kind == "mixed":
        axis = rng.choice(["x", "z"])
        target = _pose(rng, 0.002)
        target[0 if axis == "x" else 2] = rng.choice((1500.0, 3000.0, 4500.0, 9000.0)) * rng.choice((1, -1))
        return "step", {"target": target, "load_axes": [axis]}
    if kind == "move":
        return "move", {"pose": _pose(rng, 0.003)}
    if kind == "jog":
        return "jog", {"actuator": rng.choice(["X1", "X2", "Y1", "Z1", "Z2", "Z3"]),
                       "delta_m": rng.uniform(-0.003, 0.003)}
    if kind == "function":
        amplitude = [0.0] * 6
        amplitude[rng.randrange(3)] = rng.choice((0.0005, 0.002, 0.01))
        return "function", {"shape": rng.choice(["sine", "triangle"]), "space": "cartesian",
                            "amplitude": amplitude, "frequency_hz": rng.choice((0.5, 2.0, 10.0)),
                            "cycles": 1}
    if kind == "playlist":
        return "playlist", {"targets": [{"target": _pose(rng, 0.002)} for _ in range(rng.randint(1, 3))]}
    if kind == "continuous_playlist":
        return "playlist", {"targets": [{"target": _pose(rng, 0.002)} for _ in range(rng.randint(2, 4))],
                            "continuous": {"interval_s": rng.choice((0.02, 0.05, 0.1))}}
    if kind == "continuous":
        # Short intervals and a short wait for the next target: a path left without one holds
        # within a few tenths of a second, so the run's time goes to commands, not waits.
        return "continuous", {"interval_s": rng.choice((0.02, 0.05, 0.1)), "load_axes": rng.choice(([], [], ["z"])),
                              "trajectory": {"max_wait_s": 0.2}}
    if kind == "continuous_target":
        return "continuous_target", {"target": _pose(rng, rng.choice((0.001, 0.002, 0.03)))}
    if kind == "load_config":
        config = worker_config(None)
        config["ramp_hold"]["convergence_timeout_s"] = rng.choice((1.0, 1.0, 60.0))
        if rng.random() < 0.3:                  # LVDT gains: the limits are checked in their units
            config["calibration"] = {"initial_lengths_m": _nominal_lengths(),
                                     "lvdt_gains": [rng.uniform(-0.02, 0.02) for _ in range(6)]}
        return "load_config", {"config": config}
    if kind == "sensor":
        return "sensor", {"kind": rng.choice(["nan", "frozen", "none", "none"]), "channel": rng.randrange(12)}
    if kind == "stall":
        return "stall", {"actuator": rng.choice([None, None, rng.randrange(6)])}
    return kind, {}


def run(sequence: list[tuple], tmp: Path, config: dict | None = None) -> Rig:
    """Play ``sequence``; raises :class:`Violation` at the first broken invariant."""
    rig = Rig(tmp, config or worker_config(tmp))
    try:
        for index, (client, method, params, ticks) in enumerate(sequence):
            rig.index = index
            if method == "kill":
                rig.kill_worker()
            elif method == "sensor":
                rig.values[plant_link.FAULT_CHANNEL] = params["channel"]
                rig.values[plant_link.FAULT_SENSOR] = plant_link.SENSOR_FAULTS[params["kind"]]
            elif method == "stall":
                actuator = params["actuator"]
                rig.values[plant_link.FAULT_STALL] = 0 if actuator is None else actuator + 1
                if rig.hold_from is not None:       # a seized or freed piston changes how the load is
                    rig.begin_hold(PRESSURE_SETTLE_S)   # carried: the P loop's residual moves it
            else:
                rig.request(client, method, params)
            for _ in range(ticks):
                rig.tick()
        for _ in range(50):
            rig.tick()
        return rig
    except Violation as violation:
        violation.sequence = sequence[:violation.index + 1]
        raise
    finally:
        rig.close()


def shrink(sequence: list[tuple], tmp: Path, invariant: str, budget: int = 200) -> list[tuple]:
    """The shortest sequence found (removing chunks, then single commands, then ticks)
    that still breaks ``invariant``."""
    runs = 0

    def fails(candidate: list[tuple]) -> bool:
        nonlocal runs
        runs += 1
        sub = tmp / f"shrink{runs}"
        sub.mkdir()
        try:
            run(candidate, sub)
        except Violation as violation:
            return violation.invariant == invariant
        return False

    current = list(sequence)
    chunk = max(1, len(current) // 2)
    while chunk >= 1 and runs < budget:
        k, changed = 0, False
        while k < len(current) and runs < budget:
            candidate = current[:k] + current[k + chunk:]
            if candidate and fails(candidate):
                current, changed = candidate, True
            else:
                k += chunk
        if not changed:
            chunk //= 2
    for k in range(len(current)):
        if runs >= budget:
            break
        client, method, params, ticks = current[k]
        for fewer in (0, 1):
            if fewer < ticks:
                candidate = current[:k] + [(client, method, params, fewer)] + current[k + 1:]
                if fails(candidate):
                    current = candidate
                    break
    return current
