"""The station's coupled specimens: one stiffness matrix over every box's DOFs, and
the cantilever loaded at its top and its middle, through the boxes' frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker.simulation.specimens import LinearBeamColumn
from control_worker.simulation.station_specimens import make_station_specimen
from control_worker.station.config import (CantileverSpecimen, Placement, StationBox, StationConfig,
                                           StiffnessMatrixSpecimen)
from control_worker.station.frame import Frame

QUARTER_TURN = math.pi / 2
B_TURNED = Placement(position_m=(0.8, -0.3, 0.05), rotation_rad=(0.0, 0.0, QUARTER_TURN))


def _two_box_stiffness() -> np.ndarray:
    """Symmetric positive definite 12×12: each box's diagonal block, translations coupled."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(12, 12))
    k = a @ a.T * 1e5 + np.diag([2e6, 2e6, 1e7, 5e4, 5e4, 5e4] * 2)
    return (k + k.T) / 2


def _stiffness_station(k: np.ndarray, placement_b: Placement = Placement()) -> StationConfig:
    return StationConfig(boxes=[StationBox(id="A"), StationBox(id="B", placement=placement_b)],
                         specimen=StiffnessMatrixSpecimen(kind="stiffness-matrix", stiffness=k.tolist()))


def _relative(loads_b, expected) -> float:
    return float(np.max(np.abs(loads_b - expected)) / np.max(np.abs(expected)))


def test_moving_box_a_loads_box_b_by_k_ba():
    k = _two_box_stiffness()
    specimen = make_station_specimen(_stiffness_station(k))
    u_a = np.array([1e-3, -0.4e-3, 0.2e-3, 2e-3, -1e-3, 3e-3])
    loads = specimen.respond({"A": u_a, "B": np.zeros(6)})
    assert _relative(loads["B"], k[6:, :6] @ u_a) < 1e-9
    assert _relative(loads["A"], k[:6, :6] @ u_a) < 1e-9


def test_the_frames_turn_motions_and_loads():
    """Box B turned a quarter turn about z and set off: its x is the station's y."""
    k = _two_box_stiffness()
    specimen = make_station_specimen(_stiffness_station(k, B_TURNED))
    u_a = np.array([1e-3, -0.4e-3, 0.2e-3, 2e-3, -1e-3, 3e-3])
    loads = specimen.respond({"A": u_a, "B": None})            # B detached: no motion
    t_b = Frame(B_TURNED).transform
    assert _relative(loads["B"], t_b.T @ (k[6:, :6] @ u_a)) < 1e-9
    # B moving along its own x moves the station's y: A feels column 7 of K (B's y) only.
    loads = specimen.respond({"A": None, "B": np.array([1e-3, 0, 0, 0, 0, 0])})
    assert _relative(loads["A"], k[:6, 7] * 1e-3) < 1e-9
    assert _relative(loads["B"], t_b.T @ (k[6:, 7] * 1e-3)) < 1e-9
    # The block the hydraulics see, in B's frame: x and y swapped (y sign-turned).
    t = np.zeros((12, 12))
    t[:6, :6], t[6:, 6:] = np.eye(6), t_b
    np.testing.assert_allclose(specimen.elastic_stiffness_matrix(), t.T @ k @ t)
    block = specimen.elastic_stiffness("B")
    assert block[0, 0] == pytest.approx(k[7, 7]) and block[1, 1] == pytest.approx(k[6, 6])
    np.testing.assert_allclose(block, t_b.T @ k[6:, 6:] @ t_b)


def test_three_boxes_share_one_matrix():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(18, 18))
    k = a @ a.T * 1e5 + 1e6 * np.eye(18)
    k = (k + k.T) / 2
    placement_c = Placement(position_m=(0.0, 0.9, 0.0), rotation_rad=(0.0, 0.0, -QUARTER_TURN))
    config = StationConfig(boxes=[StationBox(id="A"), StationBox(id="B", placement=B_TURNED),
                                  StationBox(id="C", placement=placement_c)],
                           specimen=StiffnessMatrixSpecimen(kind="stiffness-matrix", stiffness=k.tolist()))
    specimen = make_station_specimen(config)
    u_b = np.array([0.5e-3, 0.2e-3, -0.1e-3, 1e-3, 0.0, -2e-3])
    loads = specimen.respond({"A": None, "B": u_b, "C": np.zeros(6)})
    u_station = Frame(B_TURNED).motion_to_station(u_b)
    assert _relative(loads["A"], k[:6, 6:12] @ u_station) < 1e-9
    assert _relative(loads["C"], Frame(placement_c).motion_to_box(k[12:, 6:12] @ u_station)) < 1e-9


def test_bad_motions_are_refused():
    specimen = make_station_specimen(_stiffness_station(_two_box_stiffness()))
    with pytest.raises(ValueError, match="no relative pose for box 'B'"):
        specimen.respond({"A": np.zeros(6)})
    with pytest.raises(ValueError, match="six finite values"):
        specimen.respond({"A": np.zeros(6), "B": np.array([0, 0, math.nan, 0, 0, 0])})


def test_a_station_without_a_coupled_specimen_has_none():
    with pytest.raises(ValueError, match="no coupled specimen"):
        make_station_specimen(StationConfig(boxes=[StationBox(id="A"), StationBox(id="B")]))


# ---- the cantilever --------------------------------------------------------------------
LOWER_L, UPPER_L = 0.40, 0.30


def _cantilever(segment: str = "linear-beam-column", top_position=(0.0, 0.0, -UPPER_L),
                middle_rotation=(0.0, QUARTER_TURN, 0.0), boxes=("A", "B")) -> StationConfig:
    """Box A at the top, box B at the middle (at the origin, its z turned horizontal)."""
    length = "height" if segment == "rc-pier" else "L"
    placements = {"A": Placement(position_m=top_position), "B": Placement(rotation_rad=middle_rotation),
                  "C": Placement(position_m=(1.0, 0.0, 0.0))}
    return StationConfig(
        boxes=[StationBox(id=i, placement=placements[i]) for i in boxes],
        specimen=CantileverSpecimen(kind="cantilever", top="A", middle="B", segment=segment,
                                    lower={length: LOWER_L}, upper={length: UPPER_L}))


def _in_station(specimen, loads: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {i: specimen.frames[i].motion_to_station(v) for i, v in loads.items()}


def test_moving_the_top_loads_the_middle_with_the_upper_segments_force():
    specimen = make_station_specimen(_cantilever())
    upper = LinearBeamColumn(L=UPPER_L)
    u_top = np.array([1e-3, 0.5e-3, 0.1e-3, 1e-3, -2e-3, 0.5e-3])
    loads = _in_station(specimen, specimen.respond({"A": u_top, "B": np.zeros(6)}))
    f_upper = upper.respond(u_top)
    np.testing.assert_allclose(loads["A"], f_upper, rtol=1e-12)
    np.testing.assert_allclose(loads["B"][:3], -f_upper[:3], rtol=1e-12)     # opposite, the same force
    # Equilibrium of the column with the middle held: the middle carries the top's
    # loads moved down the column, r × f with r from the middle to the top.
    r = np.array([0.0, 0.0, -UPPER_L])
    np.testing.assert_allclose(loads["B"][3:], -(f_upper[3:] + np.cross(r, f_upper[:3])), rtol=1e-12)


@pytest.mark.parametrize("segment", ["linear-beam-column", "rc-pier", "bolted-angle-column"])
def test_the_column_is_in_equilibrium(segment):
    """The base carries what the lower segment answers at the middle: the two boxes'
    loads, the top's carried down, sum to it, whatever the segment model."""
    config = _cantilever(segment)
    specimen = make_station_specimen(config)
    lower = make_station_specimen(config).lower          # the same lower segment, fresh
    u_top = np.array([0.6e-3, -0.3e-3, 0.2e-3, 1e-3, 2e-3, -1e-3])
    u_mid_station = np.array([0.2e-3, 0.1e-3, 0.05e-3, -0.5e-3, 0.4e-3, 0.3e-3])
    u_mid = specimen.frames["B"].motion_to_box(u_mid_station)
    loads = _in_station(specimen, specimen.respond({"A": u_top, "B": u_mid}))
    r = np.array([0.0, 0.0, -UPPER_L])
    total = loads["B"] + np.concatenate([loads["A"][:3], loads["A"][3:] + np.cross(r, loads["A"][:3])])
    np.testing.assert_allclose(total, lower.respond(u_mid_station), rtol=1e-9, atol=1e-9)


def _probed_stiffness(specimen) -> np.ndarray:
    """The 12×12 stiffness in station axes, [top, middle], probed DOF by DOF."""
    k = np.zeros((12, 12))
    for j in range(12):
        u = np.zeros(12)
        u[j] = 1e-6
        moves = {"A": specimen.frames["A"].motion_to_box(u[:6]), "B": specimen.frames["B"].motion_to_box(u[6:])}
        loads = _in_station(specimen, specimen.respond(moves))
        k[:, j] = np.concatenate([loads["A"], loads["B"]]) / 1e-6
    return k


def test_the_linear_column_condenses_to_one_column_of_both_lengths():
    """Reciprocity (a symmetric stiffness) and the right geometry: with the middle
    free, the top is the tip of one column of length lower + upper."""
    specimen = make_station_specimen(_cantilever())
    k = _probed_stiffness(specimen)
    np.testing.assert_allclose(k, k.T, rtol=1e-9, atol=1e-6 * np.abs(k).max())
    condensed = k[:6, :6] - k[:6, 6:] @ np.linalg.solve(k[6:, 6:], k[6:, :6])
    np.testing.assert_allclose(condensed, LinearBeamColumn(L=LOWER_L + UPPER_L).elastic_stiffness(),
                               rtol=1e-7, atol=1e-6)
    # The elastic matrix (each box's rows and columns in its frame) and the
    # hydraulics' blocks, its diagonal ones.
    t = np.zeros((12, 12))
    t[:6, :6], t[6:, 6:] = specimen.frames["A"].transform, specimen.frames["B"].transform
    np.testing.assert_allclose(specimen.elastic_stiffness_matrix(), t.T @ k @ t,
                               rtol=1e-7, atol=1e-6 * np.abs(k).max())
    for box_id, block in (("A", k[:6, :6]), ("B", k[6:, 6:])):
        t = specimen.frames[box_id].transform
        np.testing.assert_allclose(specimen.elastic_stiffness(box_id), t.T @ block @ t,
                                   rtol=1e-7, atol=1e-6 * np.abs(block).max())


def test_reset_returns_the_segments_to_virgin():
    specimen = make_station_specimen(_cantilever("rc-pier"))
    for k in range(300):                                   # past yield: damage in both segments
        specimen.respond({"A": np.array([4e-3 * math.sin(k / 15), 0, 0, 0, 0, 0]), "B": np.zeros(6)})
    specimen.reset()
    fresh = make_station_specimen(_cantilever("rc-pier"))
    u = {"A": np.array([0.3e-3, 0, 0, 0, 0, 0]), "B": np.zeros(6)}
    np.testing.assert_allclose(specimen.respond(u)["A"], fresh.respond(u)["A"], rtol=1e-12)


def test_placements_that_contradict_the_column_are_refused():
    with pytest.raises(ValueError, match=r"placed 1\.5 mm from the top of its upper segment"):
        make_station_specimen(_cantilever(top_position=(0.0, 0.0015, -UPPER_L)))
    make_station_specimen(_cantilever(top_position=(0.0, 0.0009, -UPPER_L)))      # within 1 mm


def test_a_box_off_the_column_is_refused():
    with pytest.raises(ValueError, match="box.es. C hold no part of it"):
        make_station_specimen(_cantilever(boxes=("A", "B", "C")))


def test_bad_segment_params_are_refused():
    config = StationConfig(boxes=[StationBox(id="A", placement=Placement(position_m=(0, 0, -0.305))),
                                  StationBox(id="B")],
                           specimen=CantileverSpecimen(kind="cantilever", segment="rc-pier", upper={"L": 0.3}))
    with pytest.raises(ValueError, match="unknown parameter"):
        make_station_specimen(config)

