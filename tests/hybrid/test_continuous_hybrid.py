"""Continuous hybrid runs: against the all-numerical and the ramp-hold runs, on the rate-dependent
specimen, and the error indicators' bounds. All on the virtual clock except the one ``timing`` test."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from backend.gateway.remote_box import StepResult
from backend.hybrid.continuous import ContinuousRun, IndicatorBoundExceeded
from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.model_file import load_model, parse_model
from backend.hybrid.simulated_site import HYBRID_RAMP_HOLD, SimulatedSite, simulated_site_factory
from control_worker.control.continuous import ContinuousSettings
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "hybrid"


def _model(name: str, steps: int | None = None, **continuous):
    data = load_model(EXAMPLES / name / "model.json").model_dump(mode="json", exclude_unset=True)
    if steps is not None:
        data["integrator"]["steps"] = steps
    if continuous.pop("ramp_hold", False):
        data.pop("continuous", None)
    elif continuous:
        data["continuous"] = {**(data.get("continuous") or {}), **continuous}
    return parse_model(data, source=name)


def _response(model, dofs=slice(None)):
    """Run ``model`` (continuous if it says so); its displacement history and the run."""
    simulation = build_simulation(model, simulated_site_factory())
    try:
        if model.continuous is None:
            records, runner = run(simulation), None
        else:
            runner = ContinuousRun(simulation, model.continuous)
            records = runner.run()
    finally:
        simulation.close()
    return np.array([r.displacement for r in records])[:, dofs], runner, records


def _nrms(x, reference) -> float:
    return float(np.sqrt(np.mean((x - reference) ** 2)) / np.abs(reference).max())


def test_sdof_experimental_at_real_time_follows_sdof_elastic_with_and_without_compensation():
    elastic, _, _ = _response(_model("sdof-elastic"))
    errors, delays = {}, {}
    for compensated in (True, False):
        x, runner, _ = _response(_model("sdof-experimental", time_scale=1.0,
                                        trajectory={"delay_compensation": compensated}))
        errors[compensated] = _nrms(x[:, 0], elastic[:, 0])
        delays[compensated] = runner.summary.delay_s["column"]
        assert runner.summary.late_ticks == 0
    # measured: 0.53 % with, 0.57 % without; Eq. 2.11 corrects the elastic column's lag either
    # way, compensation halves the tracking error itself
    assert errors[True] < 0.02 and errors[False] < 0.02
    assert 0.015 < delays[True] < 0.03


def test_the_bridge_holds_its_axial_load_at_every_step_and_follows_the_ramp_hold_run():
    steps = 800                                     # 8 s of the record: the strong motion
    ramp_hold, _, _ = _response(_model("skew-bridge", steps), slice(0, 2))
    x, runner, records = _response(_model("skew-bridge", steps, time_scale=10.0), slice(0, 2))
    axial = [abs(r.substructures["pier1"]["loads"][2] - 4365.2) / 4365.2 for r in records]
    assert max(axial) < 0.005                       # measured 0.40 % over the whole record
    assert runner.summary.max_load_error_ratio == pytest.approx(max(axial), rel=1e-6)
    for dof in range(2):
        assert _nrms(x[:, dof], ramp_hold[:, dof]) < 0.02     # measured 0.8-0.9 %
    assert records[-1].indicators["energy_error_ratio"] < 0.1


def test_on_the_damper_continuous_matches_the_damped_numerical_model_and_ramp_hold_does_not():
    numerical, _, _ = _response(_model("sdof-damper-numerical"))
    continuous, runner, _ = _response(_model("sdof-damper-experimental"))
    ramp_hold, _, _ = _response(_model("sdof-damper-experimental", ramp_hold=True))
    assert _nrms(continuous[:, 0], numerical[:, 0]) < 0.03          # measured 0.48 %
    assert _nrms(ramp_hold[:, 0], numerical[:, 0]) > 0.05           # it never sees the damper: 9.7 %
    assert runner.summary.test_time_s == pytest.approx(40.0, abs=0.1)   # real time: the record's 40 s


def _damped_site() -> SimulatedSite:
    specimen = SpecimenModel(kind="linear-beam-column", damper={"damping": [23632.0, 0, 0, 0, 0, 0]})
    return SimulatedSite(SimulatedBoxConfig(preset="fifth-scale-left", specimen=specimen), HYBRID_RAMP_HOLD)


def test_ramp_hold_and_continuous_differ_by_the_dampers_force():
    targets = [np.array([2e-3 * math.sin(2 * math.pi * 2.0 * k * 0.01), 0, 0, 0, 0, 0]) for k in range(1, 151)]
    held = _damped_site()
    k = np.array(held.stiffness())
    static = []
    for target in targets:
        result = held.step(target, ["displacement"] * 6)
        static.append(np.array(result.loads) - k @ (np.array(result.measured) - target))   # Eq. 2.11
    moving = _damped_site()
    session = moving.continuous(["displacement"] * 6, 10.0, ContinuousSettings(time_scale=1.0))
    samples, pending = [], list(targets)
    session.post(pending.pop(0))
    while len(samples) < len(targets):
        sample = session.tick()
        if sample is not None:
            samples.append(sample)
            if pending:
                session.post(pending.pop(0))
    session.finish()
    dynamic = [s.loads - k @ (s.measured - s.target) for s in samples]
    # the damper's force as predicted: c times the box's velocity at each sample's instant
    x = np.array([s.measured[0] for s in samples])
    t = np.array([s.time_s for s in samples])
    velocity = np.gradient(x, t)
    predicted = 23632.0 * velocity[20:-1]
    difference = np.array([d[0] - s[0] for d, s in zip(dynamic, static)])[20:-1]
    assert np.abs(predicted).max() > 400                            # a force the load cells see
    assert np.sqrt(np.mean((difference - predicted) ** 2)) / np.sqrt(np.mean(predicted ** 2)) < 0.05


class _RampHoldOnlySite:
    """A site with ramp-hold steps only (as a remote gateway): no continuous tests."""

    def step(self, target, modes):
        return StepResult(measured=list(target), loads=[0.0] * 6, converged=True)

    def stiffness(self):
        return (np.eye(6) * 1e6).tolist()

    def close(self):
        pass


def test_a_site_that_cannot_run_continuously_is_refused_before_anything_moves():
    model = _model("sdof-experimental", steps=10, time_scale=10.0)
    simulation = build_simulation(model, lambda site, sub: _RampHoldOnlySite())
    with pytest.raises(ValueError, match="cannot run continuously"):
        ContinuousRun(simulation, model.continuous)
    assert simulation.index == 0


def test_a_tracking_error_past_its_bound_stops_the_run_before_the_step_and_the_box_holds():
    model = _model("sdof-experimental", steps=400, time_scale=1.0,
                   trajectory={"delay_compensation": False}, bounds={"tracking_error_m": 5e-5})
    simulation = build_simulation(model, simulated_site_factory())
    runner = ContinuousRun(simulation, model.continuous)
    with pytest.raises(IndicatorBoundExceeded, match="tracking error") as raised:
        runner.run()
    committed = simulation.index
    assert committed == len(runner.records) and committed < 400
    assert f"step {committed + 1}:" in str(raised.value)
    box = simulation.substructures[0].site.runner
    assert box.activity is None
    held = box.daq.box.pose.copy()
    poses = []
    for _ in range(400):       # the hold drops the integrator: the servo's compliance comes back, then rest
        box.tick()
        box.time_s = box.daq.tick()
        poses.append(box.daq.box.pose.copy())
    assert np.abs(poses[-1][:3] - held[:3]).max() < 2e-4
    assert np.abs(poses[-1] - poses[199]).max() < 5e-6
    simulation.close()


def test_the_command_line_runs_continuously_and_refuses_continuous_options_on_ramp_hold():
    cli = [sys.executable, "-m", "backend.cli"]
    model = str(EXAMPLES / "sdof-experimental" / "model.json")
    done = subprocess.run(cli + ["hybrid", "run", model, "--continuous", "--time-scale", "5", "--steps", "50",
                                 "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout)["summary"]["continuous"]
    assert summary["steps"] == 50 and summary["tracking_error_p95_m"] > 0
    assert set(summary) >= {"wall_s", "test_time_s", "max_load_error_ratio", "energy_error_ratio", "delay_s"}
    refused = subprocess.run(cli + ["hybrid", "run", model, "--clock", "realtime"], capture_output=True,
                             text=True, timeout=120)
    assert refused.returncode == 2 and "only for a continuous run" in refused.stderr
    too_fast = subprocess.run(cli + ["hybrid", "run", model, "--continuous", "--time-scale", "0.5"],
                              capture_output=True, text=True, timeout=120)
    assert too_fast.returncode == 2 and "time_scale" in too_fast.stderr


@pytest.mark.timing
def test_on_the_realtime_clock_the_test_takes_the_scaled_time():
    model = _model("sdof-experimental", steps=100, time_scale=2.0, clock="realtime")
    simulation = build_simulation(model, simulated_site_factory())
    runner = ContinuousRun(simulation, model.continuous)
    started = time.perf_counter()
    runner.run()
    wall = time.perf_counter() - started
    simulation.close()
    assert runner.summary.test_time_s == pytest.approx(2.0, abs=0.01)
    assert wall >= 1.95 and runner.summary.wall_s == pytest.approx(wall, abs=0.5)


def test_the_continuous_benchmark_counts_only_a_whole_paced_run():
    from backend.hybrid.continuous_bench import check_continuous, continuous
    from control_worker.benchmark_conditions import BenchmarkConditionNotMet
    with pytest.raises(BenchmarkConditionNotMet, match="not the realtime clock") as raised:
        continuous(steps=20, clock="virtual")
    figures = raised.value.figures
    assert {"wall_s", "time_scale", "steps", "tracking_error_p95_m", "max_axial_error_ratio",
            "energy_error_ratio"} <= set(figures) and figures["steps"] == 20
    check_continuous(20, 20, "realtime", 1, 2000, 99)
    with pytest.raises(BenchmarkConditionNotMet, match="ticks came late"):
        check_continuous(20, 20, "realtime", 1, 2000, 101)
    with pytest.raises(BenchmarkConditionNotMet, match="no box held a load"):
        check_continuous(20, 20, "realtime", 0, 2000, 0)
    with pytest.raises(BenchmarkConditionNotMet, match="19 of 20 steps"):
        check_continuous(20, 19, "realtime", 1, 2000, 0)


def test_the_energy_bound_is_checked_from_its_model_time_on():
    model = _model("sdof-experimental", steps=300, time_scale=1.0,
                   bounds={"energy_error_ratio": 1e-9, "check_after_s": 0.5})
    simulation = build_simulation(model, simulated_site_factory())
    runner = ContinuousRun(simulation, model.continuous)
    try:
        with pytest.raises(IndicatorBoundExceeded, match="energy error"):
            runner.run()
    finally:
        simulation.close()
    # the first 49 steps give no ratio (the input energy is near zero); the 50th is checked
    assert [r.indicators["energy_error_ratio"] for r in runner.records] == [None] * 49
    assert simulation.index == 49
