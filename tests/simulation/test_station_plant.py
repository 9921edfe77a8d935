"""The station's plant: every box in one process, each behind its own plant link,
loaded by one coupled specimen (or each by its own), with the plant's record
of the truth in every link. Stepped by the test, on a stand-in clock, and as
its own real-time process driven through ``PlantDaq``."""

from __future__ import annotations

import math
import os
import time
import uuid

import numpy as np
import pytest

from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.plant_link import (ATTACH_REQUEST, ATTACHED_AT, CODES, COMMANDS_CHANGED_AT,
                                                MOTION_STARTED_AT, PlantDaq, read_consistent, read_truth,
                                                write_locked)
from control_worker.kinematics import Kinematics
from control_worker.processes import pid_alive
from control_worker.simulation import plant_process
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.plant_process import Plant, create_link
from control_worker.simulation.station_plant import StationPlant, parse_links, spawn_station
from control_worker.simulation.station_plant import main as station_plant_main
from control_worker.station.config import (CantileverSpecimen, Placement, StationBox, StationConfig,
                                           StiffnessMatrixSpecimen)
from control_worker.station.frame import Frame
from control_worker.worker.config import WorkerConfig

RATE_HZ = 1000.0
B_TURNED = Placement(position_m=(0.8, -0.3, 0.05), rotation_rad=(0.0, 0.0, math.pi / 2))
STROKE_M = 1.0e-3          # box A's X1 and X2: about 1 mm along its x
COMMANDS = slice(9, 15)    # the link's command field (plant_link's table)


def _stiffness() -> np.ndarray:
    """Two boxes: each its own diagonal, translations coupled at 1 kN/mm."""
    k = np.zeros((12, 12))
    for b in range(2):
        k[6 * b:6 * b + 6, 6 * b:6 * b + 6] = np.diag([2e6, 2e6, 1e7, 5e4, 5e4, 5e4])
    for i in range(3):
        k[i, 6 + i] = k[6 + i, i] = -1e6
    return k


def _worker(attached: bool = True) -> WorkerConfig:
    return WorkerConfig(hardware={"kind": "simulated", "specimen": {"kind": "rc-pier", "attached": attached}})


def _station(k: np.ndarray | None = None, b_attached: bool = True) -> StationConfig:
    specimen = None if k is None else StiffnessMatrixSpecimen(kind="stiffness-matrix", stiffness=k.tolist())
    return StationConfig(boxes=[StationBox(id="A", worker=_worker()),
                                StationBox(id="B", worker=_worker(b_attached), placement=B_TURNED)],
                         specimen=specimen)


def _links(*ids: str) -> dict[str, str]:
    tag = uuid.uuid4().hex[:8]
    return {i: f"lbcb-test-station-{tag}-{i}" for i in ids}


def _no_blocks(links: dict[str, str]) -> bool:
    return not any(os.path.exists(f"/dev/shm/{name}") for name in links.values())


@pytest.fixture
def make_plant():
    """StationPlant(config) behind fresh links; closed (every block unlinked) at the end."""
    made = []

    def make(config: StationConfig, epoch_ns: int | None = None) -> StationPlant:
        links = _links(*config.ids)
        plant = StationPlant(config, links, RATE_HZ, time.perf_counter_ns() if epoch_ns is None else epoch_ns)
        made.append((plant, links))
        return plant

    yield make
    for plant, links in made:
        plant.close()
        assert _no_blocks(links)


def _request_pressure(plant, box_id: str, state: Pressure) -> None:
    values = plant.linked[box_id].values
    values[15] = CODES[state]
    values[16] += 1


def _command(plant, box_id: str, strokes) -> None:
    write_locked(plant.linked[box_id].values, 8, COMMANDS, strokes)


def _steps(plant, n: int) -> None:
    for _ in range(n):
        plant.step()


def _loads_in_station(plant) -> dict[str, np.ndarray]:
    """The stiffness-matrix specimen's loads from the boxes' true relative poses, each in its frame."""
    specimen = plant.specimen
    u = np.concatenate([specimen.frames[i].motion_to_station(plant.boxes[i].relative_pose()) for i in "AB"])
    loads = specimen.stiffness @ u
    return {i: specimen.frames[i].motion_to_box(loads[6 * n:6 * n + 6]) for n, i in enumerate("AB")}


def _statics(box_loads: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """The actuator forces that carry ``box_loads`` at ``pose`` (the error-free box)."""
    return Kinematics(preset("fifth-scale-left")).loads_to_actuators(box_loads, pose)


# ---- coupled through the plant ---------------------------------------------------------------
def test_moving_box_a_loads_box_b_by_what_k_says(make_plant):
    k = _stiffness()
    plant = make_plant(_station(k))
    for box_id in "AB":
        _request_pressure(plant, box_id, Pressure.HIGH)
    _steps(plant, 50)
    _command(plant, "A", [STROKE_M, STROKE_M, 0, 0, 0, 0])
    _steps(plant, 600)
    expected = _loads_in_station(plant)
    b = plant.boxes["B"]
    assert np.max(np.abs(b.loads - expected["B"])) <= 1e-9 * np.max(np.abs(expected["B"]))
    # B's y is the station's −x: A's x motion, through the 1 kN/mm coupling, loads B along its y.
    assert abs(expected["B"][1]) > 500.0 and abs(expected["B"][0]) < 0.1 * abs(expected["B"][1])
    forces = []
    for _ in range(200):                                     # the load cells' noise averaged
        plant.step()
        forces.append(b.read_forces())
    want = _statics(expected["B"], b.pose)
    forces = np.mean(forces, axis=0)
    assert np.max(np.abs(forces - want)) < 0.01 * np.max(np.abs(want))


def test_stiffly_coupled_boxes_settle(make_plant):
    """Coupled by 180 kN/mm, fifteen times an oil column: the boxes' actuators
    advance in lockstep within the tick and settle where K says."""
    s, c = 2e8, 0.9
    k = np.zeros((12, 12))
    for b in range(2):
        k[6 * b:6 * b + 6, 6 * b:6 * b + 6] = np.diag([s, s, s, 5e4, 5e4, 5e4])
    for i in range(3):
        k[i, 6 + i] = k[6 + i, i] = -c * s
    plant = make_plant(_station(k))
    for box_id in "AB":
        _request_pressure(plant, box_id, Pressure.HIGH)
    _steps(plant, 50)
    _command(plant, "A", [0.1 * STROKE_M, 0.1 * STROKE_M, 0, 0, 0, 0])
    _steps(plant, 1500)
    b = plant.boxes["B"]
    assert np.isfinite(b.loads).all() and 100.0 < np.abs(b.loads).max() < 5e3
    np.testing.assert_allclose(b.loads, _loads_in_station(plant)["B"], rtol=1e-9)
    for box in plant.boxes.values():
        assert max(abs(v) for v in box.actuators.velocities_m_s) < 1e-9


def test_a_detached_box_is_held_at_its_zero_and_carries_nothing_until_attached(make_plant):
    k = _stiffness()
    plant = make_plant(_station(k, b_attached=False))
    a, b = plant.boxes["A"], plant.boxes["B"]
    _request_pressure(plant, "A", Pressure.HIGH)
    _command(plant, "A", [STROKE_M, STROKE_M, 0, 0, 0, 0])
    _steps(plant, 400)
    assert b.relative_pose() is None and not b.loads.any()
    np.testing.assert_allclose(a.loads, k[:6, :6] @ a.relative_pose(), rtol=1e-9)
    plant.linked["B"].values[ATTACH_REQUEST] += 1
    _steps(plant, 1)
    assert plant.linked["B"].values[ATTACHED_AT] == pytest.approx(plant.time_s - plant.period_s, abs=1e-9)
    _steps(plant, 10)
    np.testing.assert_allclose(b.loads, _loads_in_station(plant)["B"], rtol=1e-9)
    assert abs(b.loads[1]) > 500.0


def test_a_cantilever_station_settles_with_the_middle_pulled_back(make_plant):
    config = StationConfig(
        boxes=[StationBox(id="A", placement=Placement(position_m=(0.0, 0.0, -0.3))),
               StationBox(id="B", placement=Placement(rotation_rad=(0.0, math.pi / 2, 0.0)))],
        specimen=CantileverSpecimen(kind="cantilever", segment="rc-pier", lower={"height": 0.4},
                                    upper={"height": 0.3}))
    plant = make_plant(config)
    for box_id in "AB":
        _request_pressure(plant, box_id, Pressure.HIGH)
    _command(plant, "A", [STROKE_M, STROKE_M, 0, 0, 0, 0])
    _steps(plant, 800)
    top, middle = (plant.specimen.frames[i].motion_to_station(plant.boxes[i].loads) for i in "AB")
    assert top[0] < -1500.0                                  # the top pushed back along x
    assert middle[0] == pytest.approx(-top[0], rel=0.2)      # the middle pulled the other way
    for box in plant.boxes.values():
        assert max(abs(v) for v in box.actuators.velocities_m_s) < 1e-9   # settled, no coupled ringing


def test_boxes_with_their_own_specimens_tick_as_alone(make_plant):
    """Station specimen None: box A is bit for bit the lone box, box B untouched by it."""
    plant = make_plant(_station())
    alone = SimulatedBox(_worker().hardware, time_s=plant.time_s)
    _request_pressure(plant, "A", Pressure.HIGH)
    alone.set_pressure(Pressure.HIGH)
    for n in range(300):
        strokes = [STROKE_M * math.sin(n / 40.0)] * 2 + [0.0] * 4
        _command(plant, "A", strokes)
        alone.command(strokes)
        plant.step()
        alone.advance(plant.period_s)
    assert plant.boxes["A"].loads.tolist() == alone.loads.tolist()
    assert plant.boxes["A"].actuators.rod_forces() == alone.actuators.rod_forces()
    assert np.abs(plant.boxes["B"].loads).max() < 1.0


# ---- the truth -----------------------------------------------------------------------------
def test_the_truth_marks_motion_starts_changes_and_pressure_off(make_plant):
    plant = make_plant(_station(_stiffness()))
    values = plant.linked["A"].values
    start = plant.tick
    for box_id in "AB":
        _request_pressure(plant, box_id, Pressure.HIGH)
    _steps(plant, 30)                                       # quiet since power-up
    assert read_truth(plant.link_names["A"]) == {
        "tick": start + 30, "motion_started_at": None, "commands_changed_at": None, "pressure_off_at": None}
    for n in range(50):                                     # a ramp: a change every tick
        _command(plant, "A", [STROKE_M * (n + 1) / 50] * 2 + [0.0] * 4)
        plant.step()
    ramp_start = start + 31
    assert (values[MOTION_STARTED_AT], values[COMMANDS_CHANGED_AT]) == (ramp_start, plant.tick)
    _steps(plant, 10)
    _command(plant, "A", [0.5 * STROKE_M] * 2 + [0.0] * 4)  # after 10 quiet ticks: no new start
    plant.step()
    assert (values[MOTION_STARTED_AT], values[COMMANDS_CHANGED_AT]) == (ramp_start, plant.tick)
    _steps(plant, 20)
    _command(plant, "A", [0.0] * 6)                          # after 20: a new start
    plant.step()
    assert values[MOTION_STARTED_AT] == values[COMMANDS_CHANGED_AT] == plant.tick
    plant.linked["A"].values[17] += 1                        # A's e-stop
    plant.step()
    truth_a, truth_b = (read_truth(plant.link_names[i]) for i in "AB")
    assert truth_a["pressure_off_at"] == plant.tick == truth_a["tick"]
    assert truth_b["pressure_off_at"] is None and truth_b["motion_started_at"] is None
    plant.linked["A"].values[17] += 1                        # already off: not off again
    _steps(plant, 3)
    assert read_truth(plant.link_names["A"])["pressure_off_at"] == plant.tick - 3
    _request_pressure(plant, "B", Pressure.OFF)              # an off request counts as well
    plant.step()
    assert read_truth(plant.link_names["B"])["pressure_off_at"] == plant.tick


def test_the_one_box_plant_keeps_the_same_truth():
    name = _links("A")["A"]
    shm, values = create_link(name)
    plant = Plant(SimulatedBox(_worker().hardware), values, RATE_HZ)
    try:
        for _ in range(25):
            plant.step()
        write_locked(values, 8, COMMANDS, [STROKE_M] + [0.0] * 5)
        plant.step()
        values[17] += 1
        plant.step()
        assert read_truth(name) == {"tick": 27, "motion_started_at": 26, "commands_changed_at": 26,
                                    "pressure_off_at": None}     # the e-stop of a box already off
    finally:
        values[2] = 0
        shm.unlink()
        del plant, values
        shm.close()


class _StandInClock:
    """Wakes at the given station times, late as they are; notes the plant's tick at each wait."""

    def __init__(self, plant, ticks_s):
        self.plant, self.ticks_s, self.seen = plant, list(ticks_s), []

    def wait(self):
        self.seen.append(self.plant.tick)
        return self.ticks_s.pop(0), self.plant.period_s, 0.0, False


def test_the_plants_step_k_is_the_clocks_tick_k_after_a_late_wake(make_plant):
    """A wake 0.6 period late catches up to the nearest tick and no further: the
    next on-time tick finds the plant there, not one step ahead."""
    plant = make_plant(_station(_stiffness()), epoch_ns=time.perf_counter_ns() - 10**10)
    k0, p = plant.tick, plant.period_s
    clock = _StandInClock(plant, [(k0 + 1.6) * p, (k0 + 2.0) * p, (k0 + 3.0) * p, (k0 + 3.3) * p, (k0 + 10.0) * p])
    plant.clock = clock
    running = [True] * 5 + [False]
    plant.run(lambda: running.pop(0))
    assert clock.seen[1:] == [k0 + 2, k0 + 2, k0 + 3, k0 + 3]
    assert plant.tick == k0 + 10 and plant.time_s == pytest.approx((k0 + 10) * p)


# ---- refusals --------------------------------------------------------------------------------
def test_links_must_name_every_box_once():
    config = _station(_stiffness())
    with pytest.raises(ValueError, match="one link per box"):
        StationPlant(config, _links("A"), RATE_HZ, time.perf_counter_ns())
    with pytest.raises(ValueError, match="its own plant link"):
        StationPlant(config, {"A": "lbcb-test-same", "B": "lbcb-test-same"}, RATE_HZ, time.perf_counter_ns())
    with pytest.raises(ValueError, match="not in the future"):
        StationPlant(config, _links("A", "B"), RATE_HZ, time.perf_counter_ns() + 10**10)
    assert parse_links(["A=one", "B=two"]) == {"A": "one", "B": "two"}
    for bad in (["A"], ["D=x"], ["A="], ["A=x", "A=y"]):
        with pytest.raises(ValueError):
            parse_links(bad)


def test_the_command_line_refuses_a_station_it_cannot_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr("signal.signal", lambda *_: None)      # the test process keeps its handlers
    path = tmp_path / "station.json"
    path.write_text(_station(_stiffness()).model_dump_json())
    links = _links("A", "B")
    assert station_plant_main(["--station", str(path), "--link", f"A={links['A']}"]) == 2
    assert "one link per box" in capsys.readouterr().err
    assert station_plant_main(["--station", str(tmp_path / "none.json"), "--link", f"A={links['A']}"]) == 2
    assert _no_blocks(links)


def test_a_live_plant_behind_a_link_is_refused_and_nothing_is_left_behind():
    links = _links("A", "B")
    shm, values = create_link(links["B"])               # this process: a live plant behind B
    try:
        with pytest.raises(RuntimeError, match="already running"):
            StationPlant(_station(_stiffness()), links, RATE_HZ, time.perf_counter_ns())
        assert not os.path.exists(f"/dev/shm/{links['A']}")
    finally:
        shm.unlink()
        del values
        shm.close()


# ---- in its own process --------------------------------------------------------------------
def _wait_for_tick(link: str, tick: int, timeout_s: float = 60.0) -> None:
    """Until the plant behind ``link`` has stepped station tick ``tick`` (plant time, not the wall's)."""
    deadline = time.monotonic() + timeout_s
    while read_truth(link)["tick"] < tick:
        assert time.monotonic() < deadline, f"the plant did not reach tick {tick}"
        time.sleep(0.01)


def _mean_reading(daq: PlantDaq, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Strokes and load cells averaged over ``n`` samples, 2 ms apart."""
    strokes, forces = [], []
    for _ in range(n):
        daq.tick()
        strokes.append(daq.read_strokes())
        forces.append(daq.read_forces())
        time.sleep(2e-3)
    return np.mean(strokes, axis=0), np.mean(forces, axis=0)


def test_the_station_plant_process_couples_its_boxes(tmp_path):
    k = _stiffness()
    config = _station(k)
    path = tmp_path / "station.json"
    path.write_text(config.model_dump_json())
    links = _links("A", "B")
    epoch = time.perf_counter_ns() - 5 * 10**9              # the station's epoch 5 s ago: tick ~5000
    pid = spawn_station(str(path), links, epoch, RATE_HZ, timeout_s=120.0)   # a loaded machine starts slowly
    daqs = {}
    try:
        daqs = {i: PlantDaq(links[i]) for i in "AB"}
        for daq in daqs.values():
            daq.set_pressure(Pressure.HIGH, timeout_s=2.0)
        _wait_for_tick(links["A"], read_truth(links["A"])["tick"] + 100)   # quiet, then the stroke
        before = read_truth(links["A"])["tick"]
        daqs["A"].write_commands([STROKE_M, STROKE_M, 0, 0, 0, 0])
        after = read_truth(links["A"])["tick"]
        _wait_for_tick(links["A"], after + 1000)                            # settled
        truth = read_truth(links["A"])
        assert before <= truth["motion_started_at"] <= after + 1
        assert read_truth(links["B"])["motion_started_at"] is None
        # The plant's step counts the station's ticks, from the epoch, never ahead of them.
        assert 5000 <= read_truth(links["A"])["tick"] <= (time.perf_counter_ns() - epoch) // 10**6 + 1
        # B's load cells: K's loads at both boxes' measured poses, through B's statics.
        kin = Kinematics(preset("fifth-scale-left"))
        zero = kin.forward(np.zeros(6), guess=np.zeros(6))
        readings = {i: _mean_reading(daqs[i]) for i in "AB"}
        poses = {i: kin.forward(readings[i][0], guess=np.zeros(6)) for i in "AB"}
        frames = {"A": Frame(Placement()), "B": Frame(B_TURNED)}
        u = np.concatenate([frames[i].motion_to_station(poses[i] - zero) for i in "AB"])
        loads_b = frames["B"].motion_to_box((k @ u)[6:])
        want = kin.loads_to_actuators(loads_b, poses["B"])
        assert np.max(np.abs(want)) > 300.0
        assert np.max(np.abs(readings["B"][1] - want)) < 0.01 * np.max(np.abs(want))
    finally:
        for daq in daqs.values():
            daq.close()
        plant_process.stop(links["B"])                         # through either link: the one process
    deadline = time.monotonic() + 10.0
    while pid_alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not pid_alive(pid)
    assert _no_blocks(links)


def test_a_worker_killed_inside_a_command_write_leaves_a_block_the_next_worker_closes():
    """The sequence left odd: the plant holds its last command; the next worker's link
    rewrites the block with what the plant outputs and the plant takes its commands again."""
    name = _links("A")["A"]
    shm, values = create_link(name)
    plant = Plant(SimulatedBox(_worker().hardware), values, RATE_HZ)
    try:
        values[15], values[16] = CODES[Pressure.HIGH], values[16] + 1
        for _ in range(25):
            plant.step()
        held = _held_command(values)
        values[8] += 1                                   # the dead worker's write, begun ...
        values[9] = held[0] + 0.01                       # ... one channel of it written
        for _ in range(50):
            plant.step()
        assert plant.box.read_strokes()[0] == pytest.approx(held[0], abs=1e-4)   # the plant held
        daq = PlantDaq(name, RATE_HZ)
        try:
            assert values[8] % 2 == 0
            assert daq.read_commands() == pytest.approx(held, abs=1e-4)           # where the box is
            daq.write_commands([STROKE_M] + list(held[1:]))
            for _ in range(200):
                plant.step()
            assert plant.box.read_strokes()[0] == pytest.approx(STROKE_M, abs=2e-4)  # commands reach it
        finally:
            daq.close()
    finally:
        values[2] = 0
        shm.unlink()
        del plant, values
        shm.close()


def _held_command(values) -> list[float]:
    out = read_consistent(values, 8, COMMANDS, budget_s=0.5)
    assert out is not None
    return out.tolist()
