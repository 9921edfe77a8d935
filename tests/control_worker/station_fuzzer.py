"""The safety fuzzer over a station of two boxes: seeded sequences of commands and faults on
either box, the invariants checked at every tick from each box's plant.

Two real workers (boxes A and B of one station block, ``control_worker.station.link``), each
with its lockstep plant behind its plant link, as :mod:`safety_fuzzer` runs one; both tick in
lockstep, A then B. Every single-box invariant holds on each box, and one more across them:

6. once a box has raised the station's hold word (its e-stop, a trip or a fault: read from the
   block, not from a worker's report), every other box holds: its pistons come to rest and stay
   (invariant 3's check, from its next tick on), and it accepts no motion sent after the
   raise until its own ``fault_reset`` has been accepted. (A motion queued before the raise
   may be accepted in the tick that reads the word: that tick's control work holds it before
   anything moves, which invariant 3 checks.)
"""

from __future__ import annotations

import random
import uuid
from pathlib import Path

from safety_fuzzer import MOTIONS, PRESSURE_SETTLE_S, Rig, Violation, _one, worker_config

from control_worker.hardware import plant_link
from control_worker.station.link import StationLink

BOXES = ("A", "B")


class StationRig:
    """Two boxes of one station, each a :class:`Rig`, and invariant 6's bookkeeping."""

    def __init__(self, tmp: Path):
        self.name = f"lbcbfz-{uuid.uuid4().hex[:10]}-station"
        self.link = StationLink.create(self.name, 1000.0, BOXES, True)
        self.rigs: dict[str, Rig] = {}
        try:
            for box in BOXES:
                (tmp / box).mkdir(parents=True)
                self.rigs[box] = Rig(tmp / box, worker_config(tmp / box), station=(self.name, box))
                self._watch_replies(box)
        except BaseException:
            self.close()
            raise
        self.seen = self.link.counters()
        self.held_by: dict[str, str | None] = {box: None for box in BOXES}   # the box whose raise holds it
        self.held_since: dict[str, int] = {box: 0 for box in BOXES}         # the raise (its number) that does
        self.sent_at: dict[tuple[str, int], int] = {}                        # a request: the raises before it
        self.raises = 0
        self.index = 0

    def _watch_replies(self, box: str) -> None:
        """Invariant 6's half on the replies: no motion accepted while another box's raise holds it."""
        rig = self.rigs[box]
        reply = rig._reply

        def checked(message: dict) -> None:
            method = rig._methods.get(message.get("id"))
            sent_after = self.sent_at.pop((box, message.get("id")), 0)
            reply(message)
            if method is None or "error" in message:
                return
            name = method[0]
            if name == "fault_reset":
                self.held_by[box] = None
            elif (name in MOTIONS or name == "measure_stiffness") and self.held_by[box] is not None \
                    and sent_after >= self.held_since[box]:
                raise Violation("6", f"box {box} accepted {name} while box {self.held_by[box]}'s raise holds it",
                                self.index)
        rig._reply = checked

    def tick(self) -> None:
        for box in BOXES:
            rig = self.rigs[box]
            rig.index = self.index
            rig.tick()
            self._look_at_the_word()

    def _look_at_the_word(self) -> None:
        counters = self.link.counters()
        for k, raiser in enumerate(BOXES):
            if counters[k] != self.seen[k]:
                self.raises += 1
                for box in BOXES:
                    if box != raiser:
                        self.held_by[box], self.held_since[box] = raiser, self.raises
                        self.rigs[box].begin_hold()
        self.seen = counters

    def apply(self, box: str, client: int, method: str, params: dict) -> None:
        rig = self.rigs[box]
        if method == "kill":
            rig.kill_worker()
            self._watch_replies(box)
        elif method == "sensor":
            rig.values[plant_link.FAULT_CHANNEL] = params["channel"]
            rig.values[plant_link.FAULT_SENSOR] = plant_link.SENSOR_FAULTS[params["kind"]]
        elif method == "stall":
            actuator = params["actuator"]
            rig.values[plant_link.FAULT_STALL] = 0 if actuator is None else actuator + 1
            if rig.hold_from is not None:
                rig.begin_hold(PRESSURE_SETTLE_S)
        else:
            rig.request(client, method, params)
            self.sent_at[(box, rig.ids)] = self.raises

    def close(self) -> None:
        try:
            for rig in self.rigs.values():
                rig.close()
        finally:
            self.link.unlink()
            self.link.close()


def generate(seed: int, commands: int) -> list[tuple]:
    """A seeded sequence of (box, client, method, params, ticks after): either box's commands
    and faults, and now and then a station reset and safe start of both, as an operator does it."""
    rng = random.Random(seed)
    out: list[tuple] = []
    while len(out) < commands:
        if rng.random() < 0.1:
            client = rng.randrange(2)
            for box in BOXES:
                out += [(box, client, "fault_reset", {}, 0), (box, client, "pressure", {"state": "off"}, 0),
                        (box, client, "auto_balance", {}, 0)]
            out.append(("A", client, "status", {}, rng.choice((300, 400))))
            for box in BOXES:
                out += [(box, client, "pressure", {"state": "low"}, rng.choice((0, 5))),
                        (box, client, "pressure", {"state": "high"}, rng.choice((0, 5)))]
            continue
        method, params = _one(rng)
        ticks = rng.choice((0, 0, 0, 1, 2, 5, 20, 60, 150, 400))
        out.append((rng.choice(BOXES), rng.randrange(2), method, params, ticks))
    return out[:commands]


def run(sequence: list[tuple], tmp: Path) -> StationRig:
    """Play ``sequence``; raises :class:`Violation` at the first broken invariant."""
    station = StationRig(tmp)
    try:
        for index, (box, client, method, params, ticks) in enumerate(sequence):
            station.index = index
            station.apply(box, client, method, params)
            for _ in range(ticks):
                station.tick()
        for _ in range(50):
            station.tick()
        return station
    except Violation as violation:
        violation.sequence = sequence[:violation.index + 1]
        raise
    finally:
        station.close()
