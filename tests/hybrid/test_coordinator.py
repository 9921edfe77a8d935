"""The coordinator: alpha-OS over a model and its substructures, step records,
failures that commit nothing, and resume from a state and its history."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from backend.gateway.remote_box import RemoteRefused, StepResult
from backend.hybrid.alpha_os import AlphaOS
from backend.hybrid.coordinator import (HybridSimulation, HybridStepFailed, SiteStepFailed, StepRecord,
                                       build_simulation, run)
from backend.hybrid.model_file import parse_model
from control_worker.simulation.specimens import make_specimen

RECORDS = Path(__file__).resolve().parents[2] / "examples/ground-motions"
EL_CENTRO = RECORDS / "ImperialValley1940_ElCentroArray9_180.AT2"
RINALDI = [RECORDS / f"Northridge1994_RinaldiReceivingSta_{c}.AT2" for c in (228, 318)]
COLUMN_K = make_specimen("linear-beam-column").elastic_stiffness()


def component(path, direction, scale=1.0):
    return {"file": str(path), "format": "at2", "scale": scale, "direction": direction}


def two_piers(steps=300):
    """A deck (x, y) on two numerical RC piers at 1/5 scale (T ≈ 0.1 s), one with its axial
    force held, under the Rinaldi pair at 0.85 with baseline correction: about two yield
    drifts."""
    mapping = {"transform": {"x": [1.0, 0.0], "y": [0.0, 1.0]}, "displacement_scale": 0.2, "force_scale": 25.0}
    return {
        "name": "deck on two piers", "dofs": ["deck-x", "deck-y"], "mass": [2.0e4, 2.0e4],
        "damping": {"rayleigh": {"ratios": [0.02, 0.02], "periods_s": [0.1, 0.05]}},
        "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": steps},
        "ground_motion": {"components": [
            {**component(RINALDI[0], [1.0, 0.0], 0.85), "baseline_correction": True},
            {**component(RINALDI[1], [0.0, 1.0], 0.85), "baseline_correction": True}]},
        "substructures": [
            {"name": "pier-1", "kind": "numerical", "dofs": ["deck-x", "deck-y"],
             "mapping": {**mapping, "held_loads": {"z": 4448.0}}, "specimen": {"kind": "rc-pier"}},
            {"name": "pier-2", "kind": "numerical", "dofs": ["deck-x", "deck-y"], "mapping": mapping,
             "specimen": {"kind": "rc-pier"}}],
    }


def sdof(**changes):
    """The sdof-elastic example: 6333 kg, 1.0e6 N/m, c = 2·0.05·√(k·m), El Centro, α = −0.1."""
    spec = {"name": "sdof", "dofs": ["x"], "mass": [6333.0], "stiffness": [[1.0e6]],
            "damping": [[2 * 0.05 * (1.0e6 * 6333.0) ** 0.5]], "integrator": {"dt_s": 0.01, "alpha": -0.1},
            "ground_motion": {"components": [component(EL_CENTRO, [1.0])]}}
    spec.update(changes)
    return parse_model(spec)


def displacements(records):
    return np.array([r.displacement for r in records])


def test_sdof_is_alpha_os_on_the_record():
    """The coordinator on the one-DOF example is the integrator on f = −m·a_g, step for step."""
    model = sdof()
    simulation = build_simulation(model)
    records = run(simulation)
    assert simulation.done and len(records) == simulation.total_steps == 3999
    m, k, c = 6333.0, 1.0e6, model.damping[0][0]
    ground = model.ground_motion.components[0].record().acceleration_m_s2
    it = AlphaOS([[m]], [[c]], [[k]], 0.01, -0.1, force=[-m * ground[0]])
    expected = []
    for a_g in ground[1:]:
        it.step(lambda x: k * x, [-m * a_g])
        expected.append(it.displacement.copy())
    np.testing.assert_allclose(displacements(records), np.array(expected), rtol=0, atol=1e-15)
    assert records[9].time_s == pytest.approx(0.1) and records[9].index == 10
    assert records[9].ground_acceleration == [pytest.approx(ground[10])]


def test_a_numerical_linear_column_is_the_same_as_its_stiffness_in_the_model():
    """The spring as a linear-beam-column substructure (x at 1/20 scale, force ×k/(s_d·k_col))
    gives the linear model's response to round-off."""
    s_d = 0.05
    s_f = 1.0e6 / (s_d * COLUMN_K[0, 0])
    column = {"name": "column", "kind": "numerical", "dofs": ["x"],
              "mapping": {"transform": {"x": [1.0]}, "displacement_scale": s_d, "force_scale": s_f},
              "specimen": {"kind": "linear-beam-column"}}
    linear = run(build_simulation(sdof(integrator={"dt_s": 0.01, "alpha": -0.1, "steps": 800})))
    numerical = run(build_simulation(sdof(stiffness=[[0.0]], substructures=[column],
                                          integrator={"dt_s": 0.01, "alpha": -0.1, "steps": 800})))
    scale = np.max(np.abs(displacements(linear)))
    np.testing.assert_allclose(displacements(numerical), displacements(linear), rtol=0, atol=1e-9 * scale)
    last = numerical[-1]
    assert last.substructures["column"]["measured"][0] == pytest.approx(s_d * last.target_displacement[0])


def test_rayleigh_damping_uses_the_substructures_initial_stiffness():
    simulation = build_simulation(parse_model(two_piers(steps=10)))
    k = simulation.initial_stiffness
    np.testing.assert_allclose(k, np.diag([2 * 25.0 * 0.2 * 7.52e6] * 2), rtol=2e-3)
    w1, w2 = 2 * np.pi / 0.1, 2 * np.pi / 0.05
    a1 = 2 * (0.02 * w2 - 0.02 * w1) / (w2 ** 2 - w1 ** 2)
    a0 = 2 * 0.02 * w1 - a1 * w1 ** 2
    np.testing.assert_allclose(simulation.damping, a0 * np.diag([2.0e4] * 2) + a1 * k)


def test_resume_from_a_saved_state_gives_the_uninterrupted_result_exactly():
    """Two yielding piers, one with its axial force held: 120 steps, state and history
    through JSON, a fresh simulation restored runs to the end; the same numbers."""
    model = parse_model(two_piers())
    whole = run(build_simulation(model))
    peak = np.max(np.abs(displacements(whole)))
    assert peak > 1.5 * 1.2e-3 / 0.2               # beyond yield: the hysteresis matters

    first = build_simulation(model)
    history = run(first, should_stop=lambda: first.index >= 120)
    state = json.loads(json.dumps(first.state()))
    saved = [StepRecord.from_dict(json.loads(json.dumps(r.to_dict()))) for r in history]
    first.close()

    resumed = build_simulation(model)
    resumed.restore(state, saved)
    assert resumed.index == 120
    rest = run(resumed)
    np.testing.assert_array_equal(displacements(history + rest), displacements(whole))
    assert [r.substructures for r in rest] == [r.substructures for r in whole[120:]]


def test_resume_without_the_replay_would_differ():
    """The replay is what brings the piers' hysteresis back: the same state restored with
    a history of zero displacements (virgin piers) runs differently."""
    model = parse_model(two_piers())
    whole = run(build_simulation(model))
    first = build_simulation(model)
    history = run(first, should_stop=lambda: first.index >= 120)
    still = [StepRecord.from_dict({**r.to_dict(), "target_displacement": [0.0, 0.0]}) for r in history]
    resumed = build_simulation(model)
    resumed.restore(first.state(), still)
    rest = displacements(run(resumed))
    assert np.max(np.abs(rest - displacements(whole)[120:])) > 1e-3


def test_restore_refuses_what_does_not_fit_and_changes_nothing():
    model = parse_model(two_piers(steps=20))
    first = build_simulation(model)
    history = run(first, should_stop=lambda: first.index >= 10)
    state = first.state()
    fresh = build_simulation(model)
    before = fresh.state()
    bad = [
        (state, history[1:], "steps 1-10 in order"),
        ({**state, "d": [0.0]}, history, "2 finite values"),
        ({**state, "index": 99}, history, "outside the run's 0-20"),
        ({k: v for k, v in state.items() if k != "f_n"}, history, "f_n"),
    ]
    for bad_state, bad_history, message in bad:
        with pytest.raises(ValueError, match=message):
            fresh.restore(bad_state, bad_history)
        assert fresh.state() == before
    with pytest.raises(ValueError, match="fresh simulation"):
        first.restore(state, history)


class Flaky:
    """A substructure that fails on its n-th step."""

    name = "flaky"
    dof_indices = [0]

    def __init__(self, fail_at):
        self.calls, self.fail_at = 0, fail_at

    def initial_stiffness(self):
        return np.array([[1.0e5]])

    def restoring_force(self, d):
        self.calls += 1
        if self.calls == self.fail_at:
            raise ConnectionResetError("the site went away")
        return 1.0e5 * d

    def last_record(self):
        return {}

    def close(self):
        pass


def test_a_failing_substructure_commits_nothing():
    model = sdof(integrator={"dt_s": 0.01, "alpha": -0.1, "steps": 50})
    simulation = HybridSimulation(model, [Flaky(fail_at=6)])
    run(simulation, should_stop=lambda: simulation.index >= 5)
    before = simulation.state()
    with pytest.raises(HybridStepFailed, match="flaky: ConnectionResetError: the site went away"):
        simulation.step()
    assert simulation.state() == before and simulation.index == 5
    assert simulation.step().index == 6


def test_stepping_past_the_end_is_refused():
    simulation = build_simulation(sdof(integrator={"dt_s": 0.01, "alpha": -0.1, "steps": 3}))
    run(simulation)
    with pytest.raises(HybridStepFailed, match="all 3 steps"):
        simulation.step()


def test_an_experimental_substructure_needs_a_site():
    spec = {"name": "column", "kind": "experimental", "dofs": ["x"], "mapping": {"transform": {"x": [1.0]}},
            "site": {"kind": "simulated", "specimen": {"kind": "linear-beam-column"}}}
    with pytest.raises(ValueError, match=r"\['column'\] are experimental: this run has no site"):
        build_simulation(sdof(stiffness=[[0.0]], substructures=[spec]))


class SpringSite:
    """An ExperimentalSite that is an exact linear spring: lands on every target (refuses
    them while ``refusing`` says why)."""

    def __init__(self, k):
        self.k, self.steps, self.closed = np.asarray(k), 0, False
        self.targets, self.refusing = [], None

    def step(self, target, modes):
        if self.refusing:
            raise RemoteRefused(self.refusing)
        self.steps += 1
        self.targets.append(list(target))
        loads = self.k @ np.asarray(target)
        return StepResult(measured=list(target), loads=loads.tolist(), converged=True)

    def stiffness(self):
        return self.k.tolist()

    def close(self):
        self.closed = True


def test_an_experimental_site_through_the_factory_and_resume_without_replay():
    """An exact spring site through the factory is the linear model; on resume it is not
    replayed (the box is where it was left)."""
    stiffness = np.zeros((6, 6))
    stiffness[0, 0] = 1.0e6
    sites = []

    def factory(site_model, sub_model):
        assert site_model.kind == "simulated" and sub_model.name == "spring"
        sites.append(SpringSite(stiffness))
        return sites[-1]

    spec = {"name": "spring", "kind": "experimental", "dofs": ["x"], "mapping": {"transform": {"x": [1.0]}},
            "site": {"kind": "simulated", "specimen": {"kind": "linear-beam-column"}}}
    integrator = {"dt_s": 0.01, "alpha": -0.1, "steps": 400}
    model = sdof(stiffness=[[0.0]], substructures=[spec], integrator=integrator)
    simulation = build_simulation(model, factory)
    records = run(simulation)
    simulation.close()
    assert sites[0].closed and sites[0].steps == 400
    linear = run(build_simulation(sdof(integrator=integrator)))
    np.testing.assert_allclose(displacements(records), displacements(linear), rtol=0, atol=1e-12)
    assert records[-1].substructures["spring"]["converged"] is True

    first = build_simulation(model, factory)
    history = run(first, should_stop=lambda: first.index >= 150)
    resumed = build_simulation(model, factory)
    resumed.restore(first.state(), history)
    assert sites[-1].steps == 0
    np.testing.assert_allclose(displacements(history + run(resumed)), displacements(records), rtol=0, atol=1e-15)


def _spring_model(steps: int = 100):
    spec = {"name": "spring", "kind": "experimental", "dofs": ["x"],
            "mapping": {"transform": {"x": [1.0]}, "displacement_scale": 0.5},
            "site": {"kind": "simulated", "specimen": {"kind": "linear-beam-column"}}}
    return sdof(stiffness=[[0.0]], substructures=[spec], integrator={"dt_s": 0.01, "alpha": -0.1, "steps": steps})


def test_a_resumed_simulation_first_brings_its_sites_back_to_the_last_committed_target():
    stiffness = np.diag([2.0e6, 1, 1, 1, 1, 1])
    sites = []

    def factory(site_model, sub_model):
        sites.append(SpringSite(stiffness))
        return sites[-1]

    model = _spring_model()
    first = build_simulation(model, factory)
    history = run(first, should_stop=lambda: first.index >= 40)
    resumed = build_simulation(model, factory)
    resumed.restore(first.state(), history)
    resumed.return_sites()
    assert sites[-1].targets == [history[-1].substructures["spring"]["target"]]      # s_d·x̃ of step 40
    assert resumed.index == 40 and resumed.step().index == 41
    fresh = build_simulation(model, factory)                      # before the first step: to the zero target
    fresh.return_sites()
    assert sites[-1].targets == [[0.0] * 6]


def test_a_site_that_refuses_the_step_back_fails_it_at_the_site_and_changes_nothing():
    stiffness = np.diag([2.0e6, 1, 1, 1, 1, 1])
    site = SpringSite(stiffness)
    model = _spring_model()
    first = build_simulation(model, lambda *_: SpringSite(stiffness))
    history = run(first, should_stop=lambda: first.index >= 10)
    resumed = build_simulation(model, lambda *_: site)
    resumed.restore(first.state(), history)
    state = resumed.state()
    site.refusing = "step increment beyond the limits: x by 0.02"
    with pytest.raises(SiteStepFailed, match="spring: the site refused the step back to the last committed "
                                             "target: step increment beyond the limits"):
        resumed.return_sites()
    with pytest.raises(SiteStepFailed, match="spring: the site refused the step: step increment"):
        resumed.step()
    assert resumed.state() == state


def test_a_site_lost_fails_the_step_at_the_site_a_numerical_models_error_not(monkeypatch):
    model = sdof(integrator={"dt_s": 0.01, "alpha": -0.1, "steps": 50})
    lost = HybridSimulation(model, [Flaky(fail_at=2)])         # not numerical: its own error is the site's
    lost.step()
    with pytest.raises(SiteStepFailed, match="flaky: ConnectionResetError"):
        lost.step()
    simulation = build_simulation(parse_model(two_piers(steps=5)))
    pier = simulation.substructures[0]

    def broken(d):
        raise ZeroDivisionError("the model's own error")

    monkeypatch.setattr(pier, "restoring_force", broken)
    with pytest.raises(HybridStepFailed, match="pier-1: ZeroDivisionError") as failed:
        simulation.step()
    assert not isinstance(failed.value, SiteStepFailed)              # the same step would fail again


def test_a_diverged_integration_fails_before_any_site_is_asked():
    site = SpringSite(np.diag([2.0e6, 1, 1, 1, 1, 1]))
    simulation = build_simulation(_spring_model(), lambda *_: site)
    simulation.step()
    simulation.integrator.velocity = np.array([np.inf])
    with pytest.raises(HybridStepFailed, match="diverged") as failed:
        simulation.step()
    assert not isinstance(failed.value, SiteStepFailed) and site.steps == 1


def test_records_round_trip_through_json():
    simulation = build_simulation(parse_model(two_piers(steps=5)))
    record = simulation.step()
    again = StepRecord.from_dict(json.loads(json.dumps(record.to_dict())))
    assert again == record
    assert set(record.substructures) == {"pier-1", "pier-2"}
    assert record.substructures["pier-1"]["loads"][2] == pytest.approx(4448.0, abs=1e-3)


def test_the_coordinators_own_cost_per_step_is_well_under_a_millisecond():
    """30 global DOFs, the linear part only (no substructure): CPU time per step (the
    process's, so other work on the machine does not count) below 1 ms on average."""
    n = 30
    k = 2e7 * (2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1))
    spec = {"name": "chain", "dofs": [f"d{i}" for i in range(n)], "mass": [1.0e4] * n, "stiffness": k.tolist(),
            "damping": {"rayleigh": {"ratios": [0.05, 0.05], "modes": [1, 5]}},
            "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": 1000},
            "ground_motion": {"components": [component(EL_CENTRO, [1.0] * n)]}}
    simulation = build_simulation(parse_model(spec))
    start = time.process_time()
    run(simulation)
    assert (time.process_time() - start) / 1000 < 1e-3
