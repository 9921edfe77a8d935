"""Local sites on the boxes of a station: a site names its box, the backend's factory steps it
on that box's state (``station.view``), a box the station lacks is refused before the run
starts, and the sites of two boxes step concurrently, each on a thread of its own."""

from __future__ import annotations

import threading
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from backend.core.config import Settings
from backend.gateway.remote_box import RemoteRefused, StepResult
from backend.hybrid.coordinator import SiteStepFailed, build_simulation, run
from backend.hybrid.model_file import ModelFileError, parse_model
from backend.runtime.station import Station
from backend.services.hybrid_local_site import LocalSite, backend_site_factory, box_state
from control_worker.station.config import StationBox, StationConfig

RECORDS = Path(__file__).resolve().parents[2] / "examples/ground-motions"
EL_CENTRO = RECORDS / "ImperialValley1940_ElCentroArray9_180.AT2"
SPRING_N_PER_M = 5.0e5
#: How long a site's step waits for the other site's step to be under way too, s.
MEET_TIMEOUT_S = 30.0


def _two_springs(boxes=("A", "B"), steps: int = 40) -> dict:
    """A one-DOF frame on two experimental springs, each a local site on its box."""
    return {"name": "two springs", "dofs": ["x"], "mass": [6333.0], "stiffness": [[0.0]],
            "damping": [[500.0]], "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": steps},
            "ground_motion": {"components": [{"file": str(EL_CENTRO), "format": "at2", "direction": [1.0]}]},
            "substructures": [{"name": f"spring-{box}", "kind": "experimental", "dofs": ["x"],
                               "mapping": {"transform": {"x": [1.0]}}, "site": {"kind": "local", "box": box}}
                              for box in boxes]}


def test_a_local_site_is_box_a_unless_it_names_another_and_one_substructure_per_box():
    document = _two_springs()
    del document["substructures"][0]["site"]["box"]
    model = parse_model(document)
    assert model.local_boxes() == ["A", "B"]
    assert model.model_dump(mode="json")["substructures"][0]["site"] == {"kind": "local", "box": "A"}
    same_box = _two_springs()
    same_box["substructures"][1]["site"]["box"] = "A"
    with pytest.raises(ModelFileError, match=r"'spring-A' and 'spring-B' both run on box A: one experimental"):
        parse_model(same_box)
    with pytest.raises(ModelFileError, match=r"substructures\.0\.experimental\.site\.local\.box"):
        parse_model(_two_springs(boxes=("D", "B")))


class Spring:
    """An exact spring site along x; each step first waits (``meet``) until the other site's
    step is under way too, so two sites stepped one after the other never get past it."""

    def __init__(self, meet: threading.Barrier | None = None, refusing: str | None = None):
        self.meet, self.refusing = meet, refusing
        self.targets: list[list[float]] = []
        self.threads: set[str] = set()

    def step(self, target, modes) -> StepResult:
        self.threads.add(threading.current_thread().name)
        if self.meet is not None:
            self.meet.wait(MEET_TIMEOUT_S)
        if self.refusing:
            raise RemoteRefused(self.refusing)
        self.targets.append(list(target))
        return StepResult(measured=list(target), loads=[SPRING_N_PER_M * target[0], 0, 0, 0, 0, 0], converged=True)

    def stiffness(self):
        return np.diag([SPRING_N_PER_M, 1, 1, 1, 1, 1]).tolist()

    def close(self):
        pass


def _factory(sites: dict):
    return lambda site, substructure: sites[site.box]


def test_the_sites_of_two_boxes_step_at_once_each_on_its_own_thread():
    meet = threading.Barrier(2)
    sites = {"A": Spring(meet), "B": Spring(meet)}
    records = run(build_simulation(parse_model(_two_springs()), _factory(sites)))
    assert len(records) == 40 and not meet.broken            # one after the other, the barrier breaks
    assert sites["A"].threads.isdisjoint(sites["B"].threads)
    one_spring = parse_model({**_two_springs(), "stiffness": [[2 * SPRING_N_PER_M]], "substructures": []})
    np.testing.assert_allclose([r.displacement for r in records], [r.displacement for r in run(
        build_simulation(one_spring))], rtol=0, atol=1e-12)
    assert sites["A"].targets == sites["B"].targets


def test_a_site_that_refuses_lets_the_other_end_its_step_and_both_causes_are_said():
    meet = threading.Barrier(2)
    sites = {"A": Spring(meet, refusing="limits-violated: x beyond its band"), "B": Spring(meet)}
    simulation = build_simulation(parse_model(_two_springs()), _factory(sites))
    with pytest.raises(SiteStepFailed, match="spring-A: the site refused the step: limits-violated"):
        simulation.step()
    assert simulation.index == 0 and len(sites["B"].targets) == 1          # B ended its step, nothing committed
    sites["B"].refusing = "the control worker restarted; the box holds"
    with pytest.raises(SiteStepFailed, match=r"spring-A: .*limits-violated.*; spring-B: .*worker restarted"):
        simulation.step()


@pytest.fixture
def station(tmp_path):
    """The application state of a two-box station (its runtime objects stand-ins)."""
    state = SimpleNamespace(bridge="bridge of A", telemetry="telemetry of A", supervisor=None,
                            remote_control=SimpleNamespace(holder=None))
    config = StationConfig(boxes=[StationBox(id="A"), StationBox(id="B")])
    state.station = Station(config, Settings(data_dir=tmp_path), state)
    state.station.box("B").bridge = "bridge of B"
    return state


def test_the_backends_factory_steps_each_local_site_on_its_box(station):
    factory = backend_site_factory(station, lambda: None)
    model = parse_model(_two_springs())
    on_a, on_b = (factory(sub.site, sub) for sub in model.substructures)
    assert isinstance(on_b, LocalSite) and on_b.state.bridge == "bridge of B" and on_a.state.bridge == "bridge of A"
    assert on_b.state.remote_control is station.remote_control          # the station's one remote holder
    assert box_state(SimpleNamespace(bridge="one box"), "A").bridge == "one box"


def test_a_box_the_station_lacks_is_refused_naming_the_substructure_and_the_boxes(station):
    factory = backend_site_factory(station, lambda: None)
    model = parse_model(_two_springs(boxes=("A", "C")))
    with pytest.raises(ValueError, match=r"substructure 'spring-C': no box 'C' in this station \(boxes: A, B\)"):
        factory(model.substructures[1].site, model.substructures[1])
    with pytest.raises(ValueError, match=r"no box 'B' here: this backend runs one box \(A\)"):
        box_state(SimpleNamespace(), "B")


def test_a_run_on_a_box_the_station_lacks_does_not_start(station):
    from backend.services.hybrid_archive import HybridRunRefused
    from backend.services.hybrid_runs import HybridRunEngine, _Active

    engine = HybridRunEngine(None, lambda withdrawn: backend_site_factory(station, withdrawn))
    with pytest.raises(HybridRunRefused, match=r"the run cannot start: substructure 'spring-C': no box 'C' in this "
                                               r"station \(boxes: A, B\)"):
        engine._build(_Active(1, 1), parse_model(_two_springs(boxes=("C", "A"))))
