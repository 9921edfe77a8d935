"""A two-box station on one simulated specimen, end to end on the real-time clock.

The backend runs with two real control workers (boxes A and B, each its own process,
shared memory, journal and limits) and the station's plant process simulating both boxes
and the specimen between them: a stiffness matrix over both boxes' attachment DOFs, box B
placed 1 m along the station's x and turned 90° about z, so every figure goes through the
placements. What happened is read from the plant's own record of the truth (the station
ticks at which each box's commands started moving, last changed, and its pressure went
off: ``control_worker.hardware.plant_link.read_truth``), not from the workers' reports.

- a station step: both ramps start on the same station tick (skew ≤ 1 tick at the plant),
  and the holds overlap;
- the coupling: moving box A loads box B by what the stiffness matrix says, within 1 %;
- mixed mode across boxes: B's axial force held while A moves, the Broyden update over
  both boxes;
- an e-stop of box A (the API), and a sensor fault injected in A's plant, hold box B
  within 2 ticks.

Real time on a shared machine: marked ``timing`` (run serially, ``make test``'s second step).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from api_fixtures import running_app, wait_until
from backend.core.config import Settings
from backend.runtime.station import box_paths, install_station
from control_worker.hardware.plant_link import FAULT_CHANNEL, FAULT_SENSOR, SENSOR_FAULTS, attach, read_truth
from control_worker.station.config import StationConfig
from control_worker.station.frame import Frame

pytestmark = pytest.mark.timing

#: Each box's own column (its block) and the link between the two attachments (the coupling).
#: Soft enough that the motions here stay far inside the fifth-scale box's tight force limits.
OWN = np.diag([6.0e5, 6.0e5, 1.5e7, 2.0e4, 2.0e4, 5.0e3])
LINK = np.diag([4.0e5, 3.0e5, 5.0e6, 8.0e3, 8.0e3, 3.0e3])
STIFFNESS = np.block([[OWN + LINK, -LINK], [-LINK, OWN + LINK]])
PLACEMENT_B = {"position_m": [1.0, 0.0, 0.0], "rotation_rad": [0.0, 0.0, np.pi / 2]}
SHORT = {"ramp_time_s": 1.0, "hold_time_s": 0.5}


def _box_block(placement: dict, block: np.ndarray) -> list[list[float]]:
    """A station-frame 6×6 block in a box's own frame (its mixed mode's first K)."""
    from control_worker.station.config import Placement

    t = Frame(Placement.model_validate(placement)).transform
    return (t.T @ block @ t).tolist()


def _station() -> StationConfig:
    placements = {"A": {"position_m": [0, 0, 0], "rotation_rad": [0, 0, 0]}, "B": PLACEMENT_B}
    boxes = []
    for box_id, k in (("A", 0), ("B", 1)):
        block = STIFFNESS[6 * k:6 * k + 6, 6 * k:6 * k + 6]
        worker = {"hardware": {"kind": "simulated", "specimen": {"kind": "none"}},
                  "mixed_mode": {"initial_stiffness": _box_block(placements[box_id], block)}}
        boxes.append({"id": box_id, "worker": worker, "placement": placements[box_id]})
    return StationConfig.model_validate({"name": "two boxes, one specimen", "boxes": boxes,
                                         "specimen": {"kind": "stiffness-matrix",
                                                      "stiffness": STIFFNESS.tolist()}})


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("station") / "data"
    install_station(Settings(data_dir=data_dir), _station())
    with running_app(data_dir, live=True, worker_clock="realtime") as api:
        wait_until(lambda: all(b["connected"] for b in api.get("/api/health").json()["boxes"].values()), 30.0,
                   message="box B's worker to connect")
        _ready(api)
        yield api


def _box(api, box: str, method: str, expect: int = 200, **params):
    response = api.post(f"/api/boxes/{box}/commands/{method}", json=params)
    assert response.status_code == expect, f"box {box} {method}: {response.status_code} {response.text}"
    return response.json()


def _status(api, box: str) -> dict:
    return _box(api, box, "status")["result"]


def _wait_box(api, box: str, predicate, timeout_s: float = 30.0) -> dict:
    found = {}

    def check():
        found.update(_status(api, box))
        return predicate(found)

    wait_until(check, timeout_s, 0.05, f"box {box}'s status")
    return found


def _ready(api) -> None:
    """Control, faults cleared, pressure high on both boxes (each box's safe start)."""
    assert api.post("/api/control/claim", params={"force": "true", "reason": "station test"}).status_code == 200
    for box in ("A", "B"):
        status = _status(api, box)
        if status["fault"]:
            if status["fault"] == "e-stop" and status["pressure"] != "off":
                _box(api, box, "pressure", state="off")
            _box(api, box, "fault_reset")
        if _status(api, box)["phase"] != "idle":
            _box(api, box, "cancel")
        status = _wait_box(api, box, lambda s: s["phase"] == "idle")
        if status["pressure"] != "high":
            if status["pressure"] != "off":
                _box(api, box, "pressure", state="off")
            _box(api, box, "auto_balance")
            _wait_box(api, box, lambda s: s["balanced"] and s["phase"] == "idle")
            _box(api, box, "pressure", state="low")
            _box(api, box, "pressure", state="high")
    for box in ("A", "B"):
        _wait_box(api, box, lambda s: s["pressure"] == "high" and s["phase"] == "idle")


def _links(api) -> dict[str, str]:
    return {box: box_paths(api.settings, box).plant_link for box in ("A", "B")}


def _step(api, targets: dict, expect: int = 200, **body) -> dict:
    response = api.post("/api/station/step", json={"targets": targets, "settings": SHORT, **body}, timeout=120)
    assert response.status_code == expect, response.text
    return response.json()


def _present(api) -> dict[str, list[float]]:
    return {box: _status(api, box)["target_pose"] for box in ("A", "B")}


def test_a_station_step_starts_both_ramps_on_one_tick_and_holds_them_together(station):
    present = _present(station)
    targets = {"A": list(np.add(present["A"], [0.0015, 0, 0, 0, 0, 0])),
               "B": list(np.add(present["B"], [0, 0.001, 0, 0, 0, 0]))}
    result = _step(station, targets)
    assert result["converged"], result
    truth = {box: read_truth(link) for box, link in _links(station).items()}
    starts = {box: t["motion_started_at"] for box, t in truth.items()}
    start_tick = result["boxes"]["A"]["start_tick"]
    assert start_tick is not None and start_tick == result["boxes"]["B"]["start_tick"]
    assert abs(starts["A"] - starts["B"]) <= 1, truth             # skew at the plant ≤ 1 tick
    assert all(abs(s - start_tick) <= 2 for s in starts.values()), (start_tick, truth)
    # The holds overlap: both boxes' commands had stopped before either box's step ended.
    ended = [t["commands_changed_at"] for t in truth.values()]
    hold_ticks = round(SHORT["hold_time_s"] * station.settings.worker_rate_hz)
    assert max(ended) - min(ended) < hold_ticks, truth


def test_moving_box_a_loads_box_b_as_the_stiffness_matrix_says(station):
    present = _present(station)
    before = _step(station, present)["boxes"]
    moved = {"A": list(np.add(present["A"], [0.002, 0, 0, 0, 0, 0])), "B": present["B"]}
    after = _step(station, moved)["boxes"]
    frames = {"A": Frame(_station().box("A").placement), "B": Frame(_station().box("B").placement)}
    du = np.concatenate([frames[b].motion_to_station(np.subtract(after[b]["measured"], before[b]["measured"]))
                         for b in ("A", "B")])
    predicted_b = frames["B"].motion_to_box((STIFFNESS @ du)[6:])
    measured_b = np.subtract(after["B"]["loads"], before["B"]["loads"])
    # Box A moved 2 mm along the station's x: box B (turned 90°) is pulled along its own -y.
    assert abs(predicted_b[1]) > 600.0
    forces = slice(0, 3)
    error = np.linalg.norm(measured_b[forces] - predicted_b[forces]) / np.linalg.norm(predicted_b[forces])
    assert error <= 0.01, (measured_b, predicted_b)


def test_mixed_mode_holds_box_b_axial_force_while_box_a_moves(station):
    present = _present(station)
    target_b = list(present["B"])
    target_b[2] = 4000.0                                           # B's axial force, N
    result = _step(station, {"A": list(np.add(present["A"], [-0.001, 0, 0, 0, 0, 0])), "B": target_b},
                   load_axes={"B": ["z"]})
    assert result["converged"], result
    tolerance = _station().box("B").worker.mixed_mode.load_tolerance[2]
    assert abs(result["boxes"]["B"]["loads"][2] - 4000.0) <= tolerance
    assert np.isclose(result["boxes"]["A"]["measured"][0], present["A"][0] - 0.001, atol=2e-5)


def _long_ramp(api) -> None:
    """A slow station step on both boxes, left running (its request in a thread)."""
    import threading

    present = _present(api)
    targets = {"A": list(np.add(present["A"], [0.002, 0, 0, 0, 0, 0])),
               "B": list(np.add(present["B"], [0.002, 0, 0, 0, 0, 0]))}
    thread = threading.Thread(target=lambda: api.post(
        "/api/station/step", json={"targets": targets, "settings": {"ramp_time_s": 8.0, "hold_time_s": 0.5}},
        timeout=60), daemon=True)
    thread.start()
    wait_until(lambda: all(_status(api, b)["phase"] == "ramp" for b in ("A", "B")), 10.0, 0.02,
               "both boxes ramping")
    time.sleep(1.0)


def test_an_estop_of_box_a_holds_box_b_within_two_ticks(station):
    _ready(station)
    _long_ramp(station)
    _box(station, "A", "estop")
    links = _links(station)
    wait_until(lambda: read_truth(links["A"])["pressure_off_at"] is not None, 5.0, 0.02, "A's pressure off")
    time.sleep(0.3)
    a, b = read_truth(links["A"]), read_truth(links["B"])
    assert b["commands_changed_at"] - a["pressure_off_at"] <= 2, (a, b)
    assert b["tick"] - b["commands_changed_at"] > 100, b         # and B stays held
    status_b = _status(station, "B")
    assert status_b["fault"] and "box A" in status_b["fault_reason"], status_b
    assert status_b["pressure"] == "high"                         # held, not dropped
    refused = station.post("/api/boxes/B/commands/jog", json={"actuator": "X1", "delta_m": 1e-4})
    assert refused.status_code == 409, refused.text               # nothing moves until the reset


def test_a_sensor_fault_in_box_a_holds_both(station):
    _ready(station)
    _long_ramp(station)
    links = _links(station)
    shm, values = attach(links["A"])
    try:
        values[FAULT_CHANNEL] = 2
        values[FAULT_SENSOR] = SENSOR_FAULTS["nan"]               # A's Y1 LVDT reads NaN
        wait_until(lambda: _status(station, "A")["phase"] != "ramp", 5.0, 0.02, "A to hold on its sensor fault")
        time.sleep(0.3)
        a, b = read_truth(links["A"]), read_truth(links["B"])
        # A held on the tick after its last ramp command (a NaN stroke holds the command where
        # it was: no change marks it); B's hold is its commands' last change.
        a_held = a["commands_changed_at"] + 1
        assert b["commands_changed_at"] - a_held <= 2, (a, b)
        assert b["tick"] - b["commands_changed_at"] > 100, b
        assert "box A" in _status(station, "B")["fault_reason"]
    finally:
        values[FAULT_SENSOR] = SENSOR_FAULTS["none"]
        del values
        shm.close()
    reset = station.post("/api/station/reset")
    assert reset.status_code == 200, reset.text
    assert not any(_status(station, b)["fault"] for b in ("A", "B"))
