"""Every box of a station simulated in one real-time process, each behind its own plant link.

``python -m control_worker.simulation.station_plant --station FILE --link A=NAME
--link B=NAME [--epoch-ns N] [--rate 1000] [--rt-priority 40] [--cpu 0]``
builds one :class:`~control_worker.simulation.box.SimulatedBox` per box of the
station document (its worker configuration's simulated ``hardware``) and one
plant link block per box, created as the one-box plant creates its own
(``plant_process.create_link``: a dead plant's block is reclaimed, a live
plant's refused), so each box's worker reaches its box through an unchanged
``PlantDaq``. The plant ticks on ``RealtimeClock(rate, origin_ns=epoch)``: its
step k is the station's tick k, its time the station's (s since the epoch).

Each tick, for every box, the link's requests exactly as the one-box plant
takes them (``plant_process.LinkedBox``: a pressure request before the e-stop,
the attachment, fault injection, the commands); then:

- the station's ``specimen`` None: every box advances with its own specimen,
  as its one-box plant would;
- a coupled specimen (``station_specimens``): the motion phase of every box,
  then the specimen answers every box's relative pose at once and each box
  takes its loads (each box's own specimen in its hardware section is not
  used). Within the tick the pistons push against the loads of its start plus
  the specimen's elastic stiffness times the motion since, as one box's
  hydraulics do (``simulation/hydraulics.py``), but over every box: the
  boxes' actuators advance in lockstep, in as many sub-ticks as the box that
  needs most substeps, each sub-tick against f₀ + C·(x − x₀) over all the
  boxes' pistons, C the specimen's stiffness in actuator space (G_b·K_ba·J_a⁻¹
  blockwise, symmetrised, refreshed with the boxes' dynamics and at every
  attachment; a detached box's rows and columns zero). Advanced one after the
  other a tick at a time instead, two boxes coupled by 15 kN/mm ring up and
  diverge in 1.3 s, by 30 kN/mm in 0.3 s.

then the readings of every box are published, the truth recorded in every link
(``plant_link.read_truth``). It catches up after a stall as the one-box plant
does (``plant_process.run_in_real_time``). SIGTERM through any of its links
(``plant_process.stop``) stops it and unlinks every block.
"""

from __future__ import annotations

import argparse
import gc
import signal
import sys
import time
from multiprocessing import shared_memory

import numpy as np

from control_worker.hardware.plant_link import MAGIC
from control_worker.simulation.box import DYNAMICS_REFRESH_TICKS, SimulatedBox
from control_worker.simulation.plant_process import LinkedBox, create_link, run_in_real_time, start_detached
from control_worker.simulation.station_specimens import make_station_specimen
from control_worker.station.config import BOX_IDS, StationConfig
from control_worker.worker import realtime
from control_worker.worker.clock import RealtimeClock


class StationPlant:
    """The station's boxes, their links and their specimen(s), stepped together.

    Parameters
    ----------
    config : StationConfig
        Every box's hardware is ``simulated``.
    links : dict of box id to str
        One plant-link name per box of the station, distinct.
    rate_hz : float
    epoch_ns : int
        The station's epoch, a ``time.perf_counter_ns()`` instant not in the future.

    Raises
    ------
    ValueError
        The links do not name every box once, a box is not simulated, the rate
        or epoch is invalid, or the coupled specimen does not fit the station.
    RuntimeError
        A live plant runs behind one of the links. Nothing is left behind.

    Attributes
    ----------
    boxes : dict of box id to SimulatedBox
    link_names : dict of box id to str
    linked : dict of box id to LinkedBox
        Each box with its link block's values.
    specimen : StiffnessMatrixStation, CantileverStation or None
        The coupled specimen; None: each box its own.
    """

    def __init__(self, config: StationConfig, links: dict[str, str], rate_hz: float, epoch_ns: int):
        _check_links(config, links)
        self.link_names = dict(links)
        driven = [box.id for box in config.boxes if box.worker.hardware.kind != "simulated"]
        if driven:
            raise ValueError(f"box(es) {', '.join(driven)} drive real hardware: a station plant simulates boxes")
        self.clock = RealtimeClock(rate_hz, origin_ns=epoch_ns)
        self.period_s = self.clock.period_s
        self.tick = self.clock.tick_at(time.perf_counter_ns())
        self.time_s = self.tick * self.period_s
        self.specimen = make_station_specimen(config) if config.coupled else None
        self.boxes = {box.id: SimulatedBox(box.worker.hardware, time_s=self.time_s) for box in config.boxes}
        if self.specimen is not None:
            for box_id, box in self.boxes.items():
                box.couple(self.specimen.elastic_stiffness(box_id))
            self._refresh_coupling()
        self._shms: list[shared_memory.SharedMemory] = []
        self.linked: dict[str, LinkedBox] = {}
        try:
            for box_id in self.boxes:
                self._open_link(box_id, links[box_id])
        except (RuntimeError, OSError):
            self.close()
            raise
        self.publish()
        for linked in self.linked.values():
            linked.values[0] = MAGIC             # ready: readings are valid from here on

    def _open_link(self, box_id: str, name: str) -> None:
        """Create ``name``'s block (``plant_process.create_link``) with box ``box_id`` behind it."""
        shm, values = create_link(name)
        self._shms.append(shm)
        self.linked[box_id] = LinkedBox(self.boxes[box_id], values, self.tick)

    def step(self) -> None:
        """One station tick: every link's requests, every box's tick, the truth."""
        tick = self.tick + 1
        for linked in self.linked.values():
            linked.take_requests(tick)
        if self.specimen is None:
            for box in self.boxes.values():
                box.advance(self.period_s)
        else:
            self._advance_coupled_actuators()
            for box in self.boxes.values():
                box.follow_actuators(self.period_s)
            loads = self.specimen.respond({box_id: box.relative_pose() for box_id, box in self.boxes.items()})
            for box_id, box in self.boxes.items():
                box.apply_loads(loads[box_id] if box.specimen_attached else None)
        self.tick = tick
        self.time_s = tick * self.period_s
        for linked in self.linked.values():
            linked.finish(tick)

    def _refresh_coupling(self) -> None:
        """C, the specimen's elastic stiffness in actuator space at the present
        poses (a detached box's rows and columns zero), and the sub-ticks."""
        k = self.specimen.elastic_stiffness_matrix()
        boxes = list(self.boxes.values())
        maps = [box.actuator_maps() for box in boxes]
        coupling = np.zeros_like(k)
        for b, (box_b, (g_b, _)) in enumerate(zip(boxes, maps)):
            for a, (box_a, (_, j_inv_a)) in enumerate(zip(boxes, maps)):
                if box_b.specimen_attached and box_a.specimen_attached:
                    coupling[6 * b:6 * b + 6, 6 * a:6 * a + 6] = g_b @ k[6 * b:6 * b + 6, 6 * a:6 * a + 6] @ j_inv_a
        self._coupling = 0.5 * (coupling + coupling.T)
        self._attached = [box.specimen_attached for box in boxes]
        self._sub_ticks = max(box.actuators.substeps(self.period_s) for box in boxes)
        self._ticks_since_refresh = 0

    def _advance_coupled_actuators(self) -> None:
        """Every box's actuators over the tick, in lockstep sub-ticks, each against
        the forces of the tick's start plus C times every piston's motion since."""
        boxes = list(self.boxes.values())
        if (self._ticks_since_refresh >= DYNAMICS_REFRESH_TICKS
                or self._attached != [box.specimen_attached for box in boxes]):
            self._refresh_coupling()
        self._ticks_since_refresh += 1
        start = np.array([x for box in boxes for x in box.actuators.piston_strokes])
        forces = np.array([f for box in boxes for f in box.forces])
        h = self.period_s / self._sub_ticks
        for _ in range(self._sub_ticks):
            strokes = np.array([x for box in boxes for x in box.actuators.piston_strokes])
            predicted = (forces + self._coupling @ (strokes - start)).tolist()
            for b, box in enumerate(boxes):
                box.advance_actuators(h, predicted[6 * b:6 * b + 6])

    def publish(self) -> None:
        for linked in self.linked.values():
            linked.publish_at(self.time_s)

    def run(self, running) -> None:
        """Step at the station's ticks while ``running()``."""
        run_in_real_time(self, self.clock, running)

    def close(self) -> None:
        """No plant behind any link any more: every block marked and unlinked."""
        for linked in self.linked.values():
            linked.values[2] = 0
        for shm in self._shms:
            shm.unlink()                     # first: closing needs every view released
        self.linked = {}
        for shm in self._shms:
            shm.close()
        self._shms = []


def _check_links(config: StationConfig, links: dict[str, str]) -> None:
    """One link per box of the station, distinct names."""
    if sorted(links) != config.ids:
        raise ValueError(f"a station plant needs one link per box: the station has {', '.join(config.ids)}, "
                         f"links were given for {', '.join(sorted(links)) or 'none'}")
    if len(set(links.values())) != len(links):
        raise ValueError("each box needs its own plant link name")


def parse_links(values: list[str]) -> dict[str, str]:
    """``["A=NAME", ...]`` as ``{"A": "NAME", ...}``.

    Raises
    ------
    ValueError
        A value is not BOX=NAME, the box is not A-C, or a box is given twice.
    """
    links: dict[str, str] = {}
    for value in values:
        box_id, sep, name = value.partition("=")
        if not sep or box_id not in BOX_IDS or not name:
            raise ValueError(f"a link is BOX=NAME with BOX one of {', '.join(BOX_IDS)}; got {value!r}")
        if box_id in links:
            raise ValueError(f"box {box_id} has two links")
        links[box_id] = name
    return links


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m control_worker.simulation.station_plant")
    parser.add_argument("--station", required=True, help="the station document (JSON)")
    parser.add_argument("--link", action="append", required=True, metavar="BOX=NAME",
                        help="a box's plant-link shared-memory name; once per box")
    parser.add_argument("--epoch-ns", type=int, help="the station's epoch (perf_counter_ns); default now")
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--rt-priority", type=int, default=40,
                        help="SCHED_FIFO priority, below the workers' (0 for none)")
    parser.add_argument("--cpu", type=int, default=0, help="CPU to pin to (default 0: not the workers')")
    args = parser.parse_args(argv)
    state = {"running": True}
    signal.signal(signal.SIGTERM, lambda *_: state.update(running=False))
    signal.signal(signal.SIGINT, lambda *_: state.update(running=False))
    try:
        epoch_ns = time.perf_counter_ns() if args.epoch_ns is None else args.epoch_ns
        plant = StationPlant(StationConfig.load(args.station), parse_links(args.link), args.rate, epoch_ns)
    except (ValueError, RuntimeError, OSError) as exc:
        print(f"station plant: error: {exc}", file=sys.stderr)
        return 2
    realtime.apply(args.rt_priority, args.cpu)
    gc.freeze()
    gc.disable()                    # the plant's per-tick garbage has no cycles
    try:
        plant.run(lambda: state["running"])
    finally:
        plant.close()
    return 0


def spawn_station(station_path: str, links: dict[str, str], epoch_ns: int, rate_hz: float,
                  timeout_s: float = 30.0) -> int:
    """Start a detached station plant (its own session: it outlives the workers);
    wait until every link is ready; its pid. ``plant_process.stop(link)`` on any
    of the links stops it."""
    command = [sys.executable, "-m", "control_worker.simulation.station_plant", "--station", str(station_path),
               "--epoch-ns", str(int(epoch_ns)), "--rate", str(rate_hz)]
    for box_id, name in links.items():
        command += ["--link", f"{box_id}={name}"]
    return start_detached(command, list(links.values()), timeout_s)


if __name__ == "__main__":
    sys.exit(main())
