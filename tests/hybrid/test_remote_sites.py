"""Remote sites (multi-site): the coordinator drives another ``lbcb-om serve``
as a client, through its text and its binary gateway, on loopback.

Each served station is a real ``lbcb-om serve --clock virtual --remote-control``
(backend, gateway process, worker, plant) with the welded aluminium column and
the hybrid ramp-hold settings; the two-site run puts one substructure on each
station, one per protocol, and compares the history with the same model
computed with numerical columns.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from backend.gateway.access import AccessPolicy, SingleController
from backend.gateway.bench import _ServedBox, _VirtualClockBox
from backend.gateway.remote_box import RemoteRefused
from backend.gateway.text_server import TextServer
from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.model_file import RemoteSite, load_model
from backend.hybrid.remote_sites import BinaryProtocolSite, TextProtocolSite, remote_site_factory
from backend.hybrid.simulated_site import HYBRID_RAMP_HOLD, simulated_site_factory
from control_worker.simulation.specimens import make_specimen

COLUMN = make_specimen("linear-beam-column").elastic_stiffness()
RAMP_HOLD = HYBRID_RAMP_HOLD.model_dump(mode="json")
#: The binary gateway's element: the six control-point DOFs, unscaled.
IDENTITY_MAP = {"element_dofs": 6, "transform": {name: [float(i == j) for j in range(6)]
                                                  for i, name in enumerate(("x", "y", "z", "rx", "ry", "rz"))}}
#: Within the box's control error: the Cartesian image of the 10-20 µm stroke tolerances
#: (m on x, y, z; rad on the rotations, 0.01 mm over the ~0.25 m actuator spacing, with margin).
POSE_TOLERANCE_M = 30e-6
POSE_TOLERANCE = np.array([POSE_TOLERANCE_M] * 3 + [2e-4] * 3)
DISPLACEMENT = ["displacement"] * 6


class _Station(_ServedBox):
    """A served station: the welded aluminium column, hybrid ramps, the identity binary map."""

    CONFIG = {"box": {"specimen": {"kind": "linear-beam-column"}}, "ramp_hold": RAMP_HOLD,
              "mixed_mode": {"directional": RAMP_HOLD, "iterative": RAMP_HOLD},
              "initial_stiffness": COLUMN.tolist()}     # mixed mode's first K, as a lab enters it

    def __init__(self, folder: Path):
        mapping = folder / "identity-map.json"
        mapping.write_text(json.dumps(IDENTITY_MAP))
        self.ARGS = ("--openfresco-map", str(mapping))


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    with _Station(tmp_path_factory.mktemp("station")) as served:
        yield served


@pytest.fixture(scope="module")
def second_station(tmp_path_factory):
    with _Station(tmp_path_factory.mktemp("second-station")) as served:
        yield served


def _x_steps(amplitude_m: float, count: int) -> list[list[float]]:
    return [[amplitude_m * math.sin(math.pi * k / 4), 0.0, 0.0, 0.0, 0.0, 0.0] for k in range(1, count + 1)]


def _assert_reached(measured, target) -> None:
    assert np.all(np.abs(np.subtract(measured, target)) <= POSE_TOLERANCE), (measured, target)


def _assert_column_loads(result) -> None:
    """Fx is the column's lateral stiffness times x, within what the rotations' control
    error couples in (K_x,ry·θy: 6.8e5 N/rad × 2e-4 rad ≈ 140 N)."""
    assert result.loads[0] == pytest.approx(COLUMN[0, 0] * result.measured[0], abs=150.0)


def test_text_site_steps_and_reads_the_control_point(station):
    site = TextProtocolSite("127.0.0.1", station.text_port, stiffness=COLUMN)
    try:
        for target in _x_steps(1e-3, 4):
            result = site.step(target, DISPLACEMENT)
            assert result.converged
            _assert_reached(result.measured, target)
            _assert_column_loads(result)
        assert site.stiffness() == COLUMN.tolist()
    finally:
        site.close()
    assert site.closed


def test_text_site_holds_a_force_in_load_control(station):
    # Mixed mode through the gateway: x displaced, Fz held at 500 N of compression.
    site = TextProtocolSite("127.0.0.1", station.text_port)
    try:
        result = site.step([0.5e-3, 0.0, 500.0, 0.0, 0.0, 0.0], ["displacement", "displacement", "load"] +
                           ["displacement"] * 3)
        assert abs(result.loads[2] - 500.0) <= 50.0          # the worker's load tolerance on z
        assert result.measured[0] == pytest.approx(0.5e-3, abs=POSE_TOLERANCE_M)
        result = site.step([0.0] * 6, DISPLACEMENT)
        assert abs(result.measured[2]) < POSE_TOLERANCE_M
    finally:
        site.close()
    with pytest.raises(ValueError, match="initial_stiffness"):
        site.stiffness()


def test_text_site_refused_proposal_moves_nothing(station):
    site = TextProtocolSite("127.0.0.1", station.text_port)
    try:
        before = site.step([0.2e-3, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT).measured
        with pytest.raises(RemoteRefused, match="limits"):
            site.step([0.05, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)     # 50 mm in one step
        pose, _ = site.measured()
        _assert_reached(pose, before)
        assert site.step([0.0] * 6, DISPLACEMENT).converged            # the session goes on
        with pytest.raises(ValueError, match="finite"):
            site.step([math.nan] + [0.0] * 5, DISPLACEMENT)
    finally:
        site.close()


def test_text_site_refused_session():
    with pytest.raises(RemoteRefused, match="cannot reach"):
        TextProtocolSite("127.0.0.1", 1, timeout_s=2.0)


@pytest.fixture
def keyed_gateway():
    """A text gateway in this process with an API key, in front of a box that lands at once."""
    server = TextServer(SingleController(_VirtualClockBox()), AccessPolicy(api_key="lab-key"), port=0)
    yield server.start()
    server.stop()


def test_text_site_sends_the_api_key(keyed_gateway):
    with pytest.raises(RemoteRefused, match="API key"):
        TextProtocolSite("127.0.0.1", keyed_gateway, api_key="wrong")
    site = remote_site_factory(RemoteSite(kind="text", host="127.0.0.1", port=keyed_gateway,
                                          api_key="lab-key"))
    try:
        assert site.step([1e-3] + [0.0] * 5, DISPLACEMENT).measured[0] == pytest.approx(1e-3)
    finally:
        site.close()


def _at_zero(station) -> None:
    """The station's box back at zero, wherever the module's test before left it: the binary
    element's displacements count from where its session opened, the column's force from zero."""
    site = TextProtocolSite("127.0.0.1", station.text_port)
    try:
        _assert_reached(site.step([0.0] * 6, DISPLACEMENT).measured, [0.0] * 6)
    finally:
        site.close()


def test_binary_site_steps_and_stiffness(station):
    _at_zero(station)
    site = BinaryProtocolSite("127.0.0.1", station.binary_port)
    try:
        # the worker's Broyden Jacobian, from the column's elastic stiffness
        stiffness = np.array(site.stiffness())
        assert stiffness.shape == (6, 6)
        assert stiffness[0, 0] == pytest.approx(COLUMN[0, 0], rel=0.5)
        for target in _x_steps(1e-3, 4):
            result = site.step(target, DISPLACEMENT)
            _assert_reached(result.measured, target)
            _assert_column_loads(result)
        site.step([0.0] * 6, DISPLACEMENT)
    finally:
        site.close()


def test_binary_site_refused_step_ends_the_session(station):
    before = TextProtocolSite("127.0.0.1", station.text_port)
    try:
        held, _ = before.measured()                    # wherever the module's test before left it
    finally:
        before.close()
    site = BinaryProtocolSite("127.0.0.1", station.binary_port)
    with pytest.raises(RemoteRefused, match="ended the session"):
        site.step([0.05, 0.0, 0.0, 0.0, 0.0, 0.0], DISPLACEMENT)
    assert site.closed
    with pytest.raises(RemoteRefused, match="closed"):
        site.step([0.0] * 6, DISPLACEMENT)
    site.close()
    # the box held where it was: a new session starts from there
    again = TextProtocolSite("127.0.0.1", station.text_port)
    try:
        pose, _ = again.measured()
        _assert_reached(pose, held)
    finally:
        again.close()


def test_remote_site_factory_builds_each_protocol(station):
    text = remote_site_factory(RemoteSite(kind="text", host="127.0.0.1", port=station.text_port))
    assert isinstance(text, TextProtocolSite)
    text.close()
    binary = remote_site_factory(RemoteSite(kind="binary", host="127.0.0.1", port=station.binary_port))
    assert isinstance(binary, BinaryProtocolSite)
    binary.close()
    with pytest.raises(ValueError, match="no API key"):
        remote_site_factory(RemoteSite(kind="binary", host="127.0.0.1", port=station.binary_port,
                                       api_key="secret"))


# ---- the two-site run ------------------------------------------------------------------
STEPS = 50
PULSE_S, PULSE_M_S2 = 0.4, 0.1
STOREY_MASS_KG = 5000.0


def _two_storey(folder: Path, sites: tuple[dict, dict] | None) -> Path:
    """A two-storey shear frame (2 global DOFs), one aluminium column per storey: numerical
    columns when ``sites`` is None, otherwise the experimental columns on those sites."""
    record = folder / "pulse.txt"
    times = np.arange(0.0, 1.0 + 1e-9, 0.005)
    pulse = np.where(times <= PULSE_S, PULSE_M_S2 * np.sin(2 * np.pi * times / PULSE_S), 0.0)
    record.write_text("".join(f"{t:.3f} {a:.9e}\n" for t, a in zip(times, pulse)))
    storeys = []
    for name, row, site in (("ground-storey", [1.0, 0.0], sites and sites[0]),
                            ("upper-storey", [-1.0, 1.0], sites and sites[1])):
        storey = {"name": name, "dofs": ["floor-x", "roof-x"], "mapping": {"transform": {"x": row}}}
        if site is None:
            storey.update(kind="numerical", specimen={"kind": "linear-beam-column", "params": {}})
        else:
            storey.update(kind="experimental", site=site, initial_stiffness=COLUMN.tolist())
        storeys.append(storey)
    model = {"name": "two-storey", "dofs": ["floor-x", "roof-x"], "mass": [STOREY_MASS_KG] * 2,
             "damping": {"rayleigh": {"ratios": [0.02, 0.02], "modes": [1, 2]}},
             "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": STEPS},
             "ground_motion": {"components": [{"file": record.name, "format": "two-column",
                                                "direction": [1.0, 1.0]}]},
             "substructures": storeys}
    path = folder / ("two-site.json" if sites else "numerical.json")
    path.write_text(json.dumps(model))
    return path


def _history(path: Path) -> list:
    simulation = build_simulation(load_model(path), simulated_site_factory())
    try:
        return run(simulation)
    finally:
        simulation.close()


def test_two_site_run_on_loopback_matches_the_numerical_columns(station, second_station, tmp_path):
    # One storey on each station, one through each protocol: ~50 alpha-OS steps.
    sites = ({"kind": "text", "host": "127.0.0.1", "port": station.text_port},
             {"kind": "binary", "host": "127.0.0.1", "port": second_station.binary_port})
    records = _history(_two_storey(tmp_path, sites))
    for name in ("ground-storey", "upper-storey"):       # each box followed its storey drift
        drift = np.array([[r.substructures[name]["target"][0], r.substructures[name]["measured"][0]]
                          for r in records])
        assert np.abs(drift[:, 0] - drift[:, 1]).max() <= POSE_TOLERANCE_M
        assert np.abs(drift[:, 1]).max() > 0.3e-3
    remote = np.array([r.displacement for r in records])
    numerical = np.array([r.displacement for r in _history(_two_storey(tmp_path, None))])
    assert remote.shape == numerical.shape == (STEPS, 2)
    peak = np.abs(numerical).max()
    worst = np.abs(remote - numerical).max()
    print(f"\ntwo-site run: peak {peak * 1e3:.3f} mm, largest difference {worst * 1e6:.1f} µm")
    assert peak > 0.5e-3                       # the columns were worked, not left at rest
    assert worst <= max(POSE_TOLERANCE_M, 0.03 * peak)
