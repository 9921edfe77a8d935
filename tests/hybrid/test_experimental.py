"""Experimental substructures and the simulated site.

``ExperimentalSubstructure`` is checked against a linear-spring site that
misses its target by a set error (so the I-modification of Eq. 2.11 has
something to correct), and through the coordinator: a step the site refuses
commits nothing, and the run then continues exactly as an uninterrupted one.
``SimulatedSite`` is checked on the simulated box's aluminium column:
displacement steps, a held axial load, a refused target that moves nothing.
"""

from __future__ import annotations

import sys
import types
from pathlib import Path

import numpy as np
import pytest

from backend.gateway.mapping import Mapping, condensed_stiffness
from backend.gateway.remote_box import RemoteRefused, StepResult
from backend.hybrid.coordinator import build_simulation
from backend.hybrid.experimental import ExperimentalSubstructure, SiteStepResult
from backend.hybrid.model_file import load_model
from backend.hybrid.numerical import HybridStepFailed
from backend.hybrid.simulated_site import HYBRID_RAMP_HOLD, SimulatedSite, simulated_site_factory
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "hybrid"
COLUMN = make_specimen("linear-beam-column").elastic_stiffness()


def _spd(seed: int = 3) -> np.ndarray:
    """A symmetric positive definite 6×6 stiffness (N/m, N·m/rad) with coupling."""
    a = np.random.default_rng(seed).normal(size=(6, 6))
    return a @ a.T * 1e5 + np.diag([2e6, 2e6, 1e7, 1e4, 1e4, 1e4])


class SpringSite:
    """A linear spring behind the ExperimentalSite surface.

    Displacement DOFs land at target + ``miss`` (a control error); load DOFs at
    the displacement that makes their load exact. Step number ``refuse_at``
    (1-based) is refused once; ``converged`` is what every step reports.
    """

    def __init__(self, stiffness, miss=np.zeros(6), refuse_at=None, converged=True):
        self.k = np.array(stiffness, dtype=float)
        self.miss = np.array(miss, dtype=float)
        self.refuse_at = refuse_at
        self.converged = converged
        self.calls: list[tuple[list[float], list[str]]] = []
        self.closed = False

    def step(self, target, modes) -> StepResult:
        self.calls.append((list(target), list(modes)))
        if len(self.calls) == self.refuse_at:
            raise RemoteRefused("stroke limit")
        load = [j for j, m in enumerate(modes) if m == "load"]
        free = [j for j in range(6) if j not in load]
        u = np.zeros(6)
        u[free] = np.asarray(target)[free] + self.miss[free]
        if load:
            rhs = np.asarray(target)[load] - self.k[np.ix_(load, free)] @ u[free]
            u[load] = np.linalg.solve(self.k[np.ix_(load, load)], rhs)
        return SiteStepResult(measured=u.tolist(), loads=(self.k @ u).tolist(), converged=self.converged,
                              iterations=2 if load else 0)

    def stiffness(self):
        return self.k.tolist()

    def close(self):
        self.closed = True


def _mapping(held=None) -> Mapping:
    """Two global DOFs: x = 0.5·(d₀ + d₁), ry = d₁ − d₀ (rad per m), s_d 0.2, s_f 30."""
    t = np.zeros((6, 2))
    t[0] = (0.5, 0.5)
    t[4] = (-1.0, 1.0)
    return Mapping(transform=t, displacement_scale=0.2, force_scale=30.0, held_loads=held or {})


def test_target_is_scaled_held_loads_are_loads_and_the_force_is_scaled_back():
    site = SpringSite(_spd())
    mapping = _mapping({2: 1500.0})
    sub = ExperimentalSubstructure("pier", [3, 1], site, mapping)
    d = np.array([0.01, -0.004])
    force = sub.restoring_force(d)
    target, modes = site.calls[-1]
    expected = 0.2 * (mapping.transform @ d)
    expected[2] = 1500.0
    np.testing.assert_allclose(target, expected)
    assert modes == ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    record = sub.last_record()
    np.testing.assert_allclose(force, 30.0 * mapping.transform.T @ np.array(record["loads"]))
    assert record["loads"][2] == pytest.approx(1500.0)
    assert record["iterations"] == 2 and record["converged"] is True
    assert record["target"] == pytest.approx(expected.tolist())
    assert sub.dof_indices == [3, 1]


def test_initial_stiffness_is_scaled_and_the_held_dofs_condensed():
    k = _spd()
    mapping = _mapping({2: 1500.0})
    free = [0, 1, 3, 4, 5]
    # Condensing out a DOF at constant load is inverting the flexibility of the rest.
    k_condensed = np.zeros((6, 6))
    k_condensed[np.ix_(free, free)] = np.linalg.inv(np.linalg.inv(k)[np.ix_(free, free)])
    np.testing.assert_allclose(condensed_stiffness(k, ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]), k_condensed, rtol=1e-10, atol=1e-6)
    expected = 30.0 * 0.2 * mapping.transform.T @ k_condensed @ mapping.transform
    from_site = ExperimentalSubstructure("pier", [0, 1], SpringSite(k), mapping)
    np.testing.assert_allclose(from_site.initial_stiffness(), expected, rtol=1e-10)
    # The model file's matrix wins over the site's.
    given = ExperimentalSubstructure("pier", [0, 1], SpringSite(np.eye(6)), mapping, initial_stiffness=k)
    np.testing.assert_allclose(given.initial_stiffness(), expected, rtol=1e-10)


def test_the_box_displacement_error_is_corrected_with_the_initial_stiffness():
    """Eq. 2.11: on a linear specimen the corrected force is the force at the target."""
    k = _spd()
    miss = np.array([2e-5, -1e-5, 5e-6, 3e-5, -4e-5, 1e-5])
    mapping = _mapping()
    sub = ExperimentalSubstructure("pier", [0, 1], SpringSite(k, miss=miss), mapping)
    d = np.array([0.01, -0.004])
    force = sub.restoring_force(d)
    np.testing.assert_allclose(force, 30.0 * mapping.transform.T @ k @ (0.2 * mapping.transform @ d), rtol=1e-9)
    measured = np.array(sub.last_record()["loads"])
    assert np.max(np.abs(30.0 * mapping.transform.T @ measured - force)) > 1.0    # there was an error


def test_a_refused_or_unconverged_step_fails_and_records_nothing():
    site = SpringSite(_spd(), refuse_at=2)
    sub = ExperimentalSubstructure("pier", [0, 1], site, _mapping())
    sub.restoring_force([0.001, 0.0])
    before = sub.last_record()
    with pytest.raises(HybridStepFailed, match="refused.*stroke limit"):
        sub.restoring_force([0.002, 0.0])
    assert sub.last_record() == before
    stuck = ExperimentalSubstructure("pier", [0, 1], SpringSite(_spd(), converged=False), _mapping())
    with pytest.raises(HybridStepFailed, match="did not converge"):
        stuck.restoring_force([0.001, 0.0])
    assert stuck.last_record() == {}
    sub.close()
    assert site.closed


def test_wrong_mapping_or_stiffness_is_refused():
    with pytest.raises(ValueError, match="2 columns for 3 global DOFs"):
        ExperimentalSubstructure("pier", [0, 1, 2], SpringSite(_spd()), _mapping())
    with pytest.raises(ValueError, match="6x6"):
        ExperimentalSubstructure("pier", [0, 1], SpringSite(_spd()), _mapping(), initial_stiffness=np.eye(5))


def _sdof_experimental(steps: int):
    model = load_model(EXAMPLES / "sdof-experimental" / "model.json")
    return model.model_copy(update={"integrator": model.integrator.model_copy(update={"steps": steps})})


def test_a_step_the_site_refuses_commits_nothing_and_the_run_goes_on_from_there():
    model = _sdof_experimental(40)
    plain = build_simulation(model, lambda site, sub: SpringSite(COLUMN))
    reference = [plain.step() for _ in range(40)]
    refusing = SpringSite(COLUMN, refuse_at=21)
    simulation = build_simulation(model, lambda site, sub: refusing)
    for _ in range(20):
        simulation.step()
    state = simulation.state()
    with pytest.raises(HybridStepFailed, match="refused"):
        simulation.step()
    assert simulation.index == 20 and simulation.state() == state
    rest = [simulation.step() for _ in range(20)]         # the retried step 21 onwards
    assert [r.displacement for r in rest] == [r.displacement for r in reference[20:]]
    simulation.close()
    assert refusing.closed


# ---- the simulated site -----------------------------------------------------------------
@pytest.fixture(scope="module")
def column_site():
    site = SimulatedSite(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")))
    yield site
    site.close()


def test_simulated_site_reaches_displacement_targets_on_the_column(column_site):
    modes = ["displacement"] * 6
    for x in (0.5e-3, 1.0e-3, -0.5e-3):
        result = column_site.step([x, 0, 0, 0, 0, 0], modes)
        assert result.converged and result.iterations == 0
        # the strokes converge within 20 µm (X), 10 µm (Z): the pose within ~25 µm
        assert abs(result.measured[0] - x) < 25e-6
        assert result.loads[0] == pytest.approx(COLUMN[0] @ np.array(result.measured), abs=60.0)


def test_simulated_site_holds_an_axial_load(column_site):
    modes = ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    result = column_site.step([0.8e-3, 0, 1000.0, 0, 0, 0], modes)
    assert result.converged
    assert abs(result.loads[2] - 1000.0) <= 50.0                 # the default Fz tolerance
    assert abs(result.measured[0] - 0.8e-3) < 25e-6


def test_simulated_site_refuses_a_target_beyond_the_strokes_and_does_not_move(column_site):
    modes = ["displacement"] * 6
    before = column_site.step([0.3e-3, 0, 0, 0, 0, 0], modes)
    with pytest.raises(RemoteRefused, match="limit"):
        column_site.step([0.2, 0, 0, 0, 0, 0], modes)
    pose = column_site.runner.measured[2]
    assert abs(pose[0] - before.measured[0]) < 10e-6
    assert column_site.step([0.4e-3, 0, 0, 0, 0, 0], modes).converged     # a refusal latches nothing
    with pytest.raises(RemoteRefused, match="6 finite"):
        column_site.step([float("nan")] * 6, modes)


def test_factory_builds_simulated_sites_with_the_model_overrides():
    model = load_model(EXAMPLES / "sdof-experimental" / "model.json")
    data = model.model_dump(mode="json")
    data["substructures"][0]["ramp_hold"] = {"ramp_time_s": 0.1}
    data["substructures"][0]["mixed_mode"] = {"max_iterations": 7}
    sub = type(model).model_validate(data).substructures[0]
    site = simulated_site_factory()(sub.site, sub)
    assert isinstance(site, SimulatedSite)
    settings = site.controller.settings
    assert settings.max_iterations == 7
    assert settings.directional.ramp_time_s == settings.iterative.ramp_time_s == 0.1
    assert settings.directional.hold_time_s == HYBRID_RAMP_HOLD.hold_time_s     # the rest: hybrid defaults
    # measured on the box by the probe, not taken from the plant model
    np.testing.assert_allclose(np.diag(site.stiffness()), np.diag(COLUMN), rtol=0.05)
    assert not np.array_equal(site.stiffness(), COLUMN)
    site.close()
    with pytest.raises(RemoteRefused, match="closed"):
        site.step([0.0] * 6, ["displacement"] * 6)


def test_factory_refuses_a_local_site_and_delegates_remote_ones(monkeypatch):
    model = load_model(EXAMPLES / "sdof-experimental" / "model.json")
    data = model.model_dump(mode="json")
    data["substructures"][0]["site"] = {"kind": "local"}
    local = type(model).model_validate(data).substructures[0]
    with pytest.raises(ValueError, match="local site is the backend's own worker"):
        simulated_site_factory()(local.site, local)
    data["substructures"][0]["site"] = {"kind": "text", "host": "127.0.0.1", "port": 5555}
    remote = type(model).model_validate(data).substructures[0]
    built = []
    fake = types.ModuleType("backend.hybrid.remote_sites")
    fake.remote_site_factory = lambda site: built.append(site) or "a text site"
    monkeypatch.setitem(sys.modules, "backend.hybrid.remote_sites", fake)
    assert simulated_site_factory()(remote.site, remote) == "a text site"
    assert built[0].port == 5555
