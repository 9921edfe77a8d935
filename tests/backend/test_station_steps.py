"""Station steps over a stand-in of the boxes: targets checked on every box first, one start tick,
mixed mode across boxes with the Broyden update learning the coupling, every box held on a failure.

The boxes here are a linear coupled specimen behind perfect servos (the pose is the command, the
loads K_true·pose): what the algorithm does, not the workers (tests/backend/test_station_e2e.py
runs it on real workers and the station's plant).
"""

from __future__ import annotations

import types

import numpy as np
import pytest

from backend.services import station_steps
from backend.services.remote_control import RemoteRefused
from backend.services.station_steps import StationSteps, StationStepRefused, box_targets, broyden
from control_worker.station.config import Placement, StationBox, StationConfig
from control_worker.station.frame import Frame
from control_worker.worker.config import WorkerConfig


class FakeBox:
    def __init__(self, box_id: str, placement: Placement = Placement()):
        self.id = box_id
        self.placement = placement
        self.frame = Frame(placement)
        self.worker_config = WorkerConfig()


class FakeStation:
    def __init__(self, boxes):
        self.boxes = {box.id: box for box in boxes}
        self.steps = 0

    @property
    def ids(self):
        return list(self.boxes)

    def box(self, box_id):
        try:
            return self.boxes[box_id]
        except KeyError:
            raise KeyError(f"no box {box_id!r} in this station") from None

    def view(self, state, box_id):
        return self.box(box_id)

    def tick_now(self):
        return 1000


class CoupledPlant:
    """Every box's pose is its last command (perfect servos); the loads are K_true·u."""

    def __init__(self, stiffness: np.ndarray, order: list[str]):
        self.k, self.order = stiffness, order
        self.pose = {box: np.zeros(6) for box in order}
        self.sent: list[dict] = []
        self.held: list[str] = []
        self.refuse: str | None = None

    def loads(self, box: str) -> np.ndarray:
        u = np.concatenate([self.pose[b] for b in self.order])
        k = self.order.index(box)
        return (self.k @ u)[6 * k:6 * k + 6]

    def module(self, starting: dict[str, np.ndarray]):
        plant = self

        def step_until_ended(view, params, withdrawn, by="", starts_at_s=0.0):
            plant.sent.append({"box": view.id, **params})
            if plant.refuse == view.id:
                raise RemoteRefused("limits-violated: x beyond its band")
            plant.pose[view.id] = np.array(params["target"], dtype=float)
            return {"measured": plant.pose[view.id].tolist(), "loads": plant.loads(view.id).tolist(),
                    "averaged": True, "converged": True, "phase": "idle"}

        return types.SimpleNamespace(
            step_until_ended=step_until_ended,
            check_target=lambda view, target, modes: None,
            measured=lambda view: (plant.pose[view.id].tolist(), plant.loads(view.id).tolist(), None),
            stiffness=lambda view: starting[view.id].tolist(),
            present_target=lambda view: plant.pose[view.id].tolist(),
            hold_worker=lambda view, reason, by="": plant.held.append(view.id))


def _coupled_stiffness() -> np.ndarray:
    """Two boxes on one specimen: each a stiff column, coupled in x and z through the specimen."""
    single = np.diag([2e6, 2e6, 5e7, 1e5, 1e5, 1e5])
    k = np.zeros((12, 12))
    k[:6, :6] = k[6:, 6:] = single
    coupling = np.zeros((6, 6))
    coupling[0, 0], coupling[2, 2] = -8e5, -2e7
    k[:6, 6:] = k[6:, :6] = coupling
    return k


@pytest.fixture
def setup(monkeypatch):
    k = _coupled_stiffness()
    plant = CoupledPlant(k, ["A", "B"])
    starting = {"A": k[:6, :6], "B": k[6:, 6:]}          # each box's own K: the coupling unknown
    monkeypatch.setattr(station_steps, "remote_control", plant.module(starting))
    state = types.SimpleNamespace(station=FakeStation([FakeBox("A"), FakeBox("B")]),
                                  settings=types.SimpleNamespace(worker_rate_hz=1000.0))
    steps = StationSteps(state)
    yield steps, plant
    steps.close()


def test_every_box_starts_on_one_tick(setup):
    steps, plant = setup
    result = steps.run({"A": [0.001, 0, 0, 0, 0, 0], "B": [0, 0.002, 0, 0, 0, 0]})
    assert result.converged and result.number == 1
    ticks = {sent["start_tick"] for sent in plant.sent}
    assert ticks == {1000 + round(station_steps.START_MARGIN_S * 1000)}
    assert {sent["station_step"] for sent in plant.sent} == {1}
    assert np.allclose(plant.pose["B"], [0, 0.002, 0, 0, 0, 0])


def test_mixed_across_boxes_holds_a_load_on_box_b_while_box_a_moves(setup):
    """B's axial force held at 100 kN while A moves 2 mm in x and B 1 mm in x: the coupling
    (A's x and B's z through K_AB) is not in either box's K; Broyden learns enough of it."""
    steps, plant = setup
    target_b = [0.001, 0, 100e3, 0, 0, 0]
    result = steps.run({"A": [0.002, 0, 0, 0, 0, 0], "B": target_b}, load_axes={"B": ["z"]})
    assert result.converged
    fz = plant.loads("B")[2]
    tolerance = WorkerConfig().mixed_mode.load_tolerance[2]
    assert abs(fz - 100e3) <= tolerance
    assert np.isclose(plant.pose["A"][0], 0.002) and np.isclose(plant.pose["B"][0], 0.001)
    assert 1 <= result.iterations <= 6


def test_a_box_that_refuses_holds_the_others(setup):
    steps, plant = setup
    plant.refuse = "B"
    with pytest.raises(StationStepRefused, match="box B: limits-violated"):
        steps.run({"A": [0.001, 0, 0, 0, 0, 0], "B": [0.001, 0, 0, 0, 0, 0]})
    assert set(plant.held) == {"A", "B"}


def test_a_load_that_does_not_follow_holds_every_box(setup, monkeypatch):
    """A yielding specimen: the load DOF's command would run past max_step_displacement."""
    steps, plant = setup
    plant.k = plant.k * 1e-3                 # the specimen gave way: the same load needs 1000× the motion
    with pytest.raises(StationStepRefused, match="yielding|not reached"):
        steps.run({"A": [0, 0, 0, 0, 0, 0], "B": [0, 0, 100e3, 0, 0, 0]}, load_axes={"B": ["z"]})
    assert set(plant.held) == {"A", "B"}
    travel = abs(plant.pose["B"][2])
    assert travel <= WorkerConfig().mixed_mode.max_step_displacement[2] + 1e-12


def test_bad_requests_change_nothing(setup):
    steps, plant = setup
    with pytest.raises(station_steps.NoSuchBox):
        steps.run({"C": [0] * 6})
    with pytest.raises(StationStepRefused, match="six finite"):
        steps.run({"A": [0, 0, float("nan"), 0, 0, 0]})
    with pytest.raises(StationStepRefused, match="unknown DOF"):
        steps.run({"A": [0] * 6}, load_axes={"A": ["w"]})
    with pytest.raises(StationStepRefused, match="needs the box's target"):
        steps.run({"A": [0] * 6}, load_axes={"B": ["z"]})
    with pytest.raises(StationStepRefused, match="frame"):
        steps.run({"A": [0] * 6}, frame="lab")
    with pytest.raises(StationStepRefused, match="own frame"):
        steps.run({"A": [0] * 6}, frame="station", load_axes={"A": ["z"]})
    assert plant.sent == []


def test_station_frame_targets_turn_into_the_box_frame():
    turned = FakeBox("B", Placement(position_m=(1.5, 0, 0), rotation_rad=(0, 0, np.pi / 2)))
    station = FakeStation([FakeBox("A"), turned])
    targets = box_targets(station, {"B": [1.5, 0.002, 0, 0, 0, 0]}, "station")
    # B's x axis points along the station's y: 2 mm along station y is 2 mm along B's x.
    assert np.allclose(targets["B"], [0.002, 0, 0, 0, 0, 0], atol=1e-12)


def test_broyden_meets_the_secant_condition_and_skips_noise():
    rng = np.random.default_rng(3)
    k = np.diag(rng.uniform(1e5, 1e6, 12))
    du = rng.normal(0, 1e-3, 12)
    df = rng.normal(0, 1e3, 12)
    updated = broyden(k, du, df, np.full(12, 1e-6))
    assert np.allclose(updated @ du, df)                          # Eq. 5.12's secant condition
    assert broyden(k, np.full(12, 1e-7), df, np.full(12, 1e-6)) is k    # below the noise: no update


def test_a_station_document_reads_and_refuses():
    station = StationConfig(boxes=[StationBox(id="A"), StationBox(id="B")])
    assert station.ids == ["A", "B"] and not station.coupled
    with pytest.raises(ValueError, match="12×12"):
        StationConfig.model_validate({"boxes": [{"id": "A"}, {"id": "B"}],
                                      "specimen": {"kind": "stiffness-matrix", "stiffness": [[1.0]]}})
    with pytest.raises(ValueError, match="id order"):
        StationConfig.model_validate({"boxes": [{"id": "B"}, {"id": "A"}]})
    one = StationConfig.read(WorkerConfig().model_dump(mode="json"))
    assert one.ids == ["A"]
