"""The initial stiffness measured on the specimen, on the simulated box."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.stiffness_probe import (RECORD_KIND, StiffnessProbe, StiffnessProbeSettings)
from control_worker.geometry import DOF_NAMES, preset
from control_worker.limit_settings import LimitSettings
from control_worker.limits import LimitKind, LimitViolation
from control_worker.scenarios import measure_stiffness, start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen

SPECIMENS = ("linear-beam-column", "rc-pier")
# The welded column is 125 kN/mm axially: the 1 kN bound leaves a z probe of a few µm,
# a few σ of one LVDT reading (K_zz is still within 1 %: the hold averages 500 readings).
EXPECTED_WARNINGS = {"linear-beam-column": ["z: too stiff"], "rc-pier": []}
PRESET = SimulatedBoxConfig().preset


def _box(kind: str, seed: int = 0):
    return start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind=kind), seed=seed), RampHoldSettings())


@functools.cache
def _measured(kind: str):
    runner = _box(kind)
    start = runner.target_pose.copy()
    return measure_stiffness(runner), runner, start


@pytest.mark.parametrize("kind", SPECIMENS)
def test_the_probe_recovers_the_elastic_stiffness(kind):
    measurement, _, _ = _measured(kind)
    elastic = make_specimen(kind).elastic_stiffness()
    ratio = np.diag(measurement.stiffness) / np.diag(elastic)
    print(f"\n{kind}: measured/elastic diagonal {np.round(ratio, 4).tolist()}, "
          f"condition {measurement.condition_number:.1f}")
    np.testing.assert_allclose(ratio, 1.0, atol=0.10)           # the required tolerance, given noise
    # the lateral-rotation coupling (the column's K[x,ry], K[y,rx]) too
    for i, j in ((0, 4), (1, 3)):
        assert measurement.stiffness[i, j] == pytest.approx(elastic[i, j], rel=0.10)
    np.testing.assert_array_equal(measurement.stiffness, measurement.stiffness.T)
    assert measurement.usable
    assert [w[:len("z: too stiff")] for w in measurement.warnings] == EXPECTED_WARNINGS[kind]
    assert 1 < measurement.condition_number < 100


@pytest.mark.parametrize("kind", SPECIMENS)
def test_the_box_ends_where_it_started_and_the_record_says_what_was_measured(kind):
    measurement, runner, start = _measured(kind)
    np.testing.assert_allclose(runner.target_pose, start, atol=1e-12)
    np.testing.assert_allclose(measurement.measured[:3], start[:3], atol=30e-6)
    record = measurement.to_dict()
    assert record["kind"] == RECORD_KIND and record["usable"] and record["converged"]
    assert np.shape(record["stiffness"]) == np.shape(record["fitted_stiffness"]) == (6, 6)
    assert len(record["increments"]) == 18 == record["iterations"]       # small, +, − per DOF
    threshold = StiffnessProbeSettings().min_signal_to_noise
    assert min(record["load_resolution"]) > threshold
    resolved = np.array(record["displacement_resolution"]) > threshold
    assert resolved.tolist() == [not EXPECTED_WARNINGS[kind] or name != "z" for name in DOF_NAMES]


def test_the_force_bound_scales_a_stiff_dofs_probe_down():
    # the welded column is 125 kN/mm axially: the 0.1 mm probe would load it by 12 kN
    measurement, _, _ = _measured("linear-beam-column")
    bound = np.array(StiffnessProbeSettings().max_load_change)
    amplitude = np.array(StiffnessProbeSettings().amplitude)
    assert measurement.amplitudes[2] < 0.5 * amplitude[2]
    z_probes = [np.abs(p["df"]) for p in measurement.increments if p["dof"] == "z"]
    assert np.all(np.max(z_probes, axis=0) <= 1.2 * bound)
    # x is scaled by its coupling to ry (68 N·m at 0.1 mm), y is soft enough for the full probe
    x_probes = [np.abs(p["df"]) for p in measurement.increments if p["dof"] == "x"]
    assert measurement.amplitudes[0] < amplitude[0] and np.all(np.max(x_probes, axis=0) <= 1.2 * bound)
    assert measurement.amplitudes[1] == amplitude[1]


def _run(runner, procedure):
    request = next(procedure)
    while True:
        try:
            request = procedure.send(runner.run_step(*request))
        except StopIteration as done:
            return done.value


def test_probes_beyond_the_limits_are_refused_before_anything_moves():
    runner = _box("none")
    runner.limits = LimitSettings.for_preset(PRESET).build(preset(PRESET))     # the worker's: x within ±25.4 mm
    near_edge = np.zeros(6)
    for x in (0.01, 0.02, runner.limits.displacement.upper[0] - 0.05e-3):   # the + x probe is 0.1 mm
        near_edge[0] = x
        runner.run_step(near_edge)
    time_s, command = runner.time_s, list(runner.command)
    probe = StiffnessProbe(runner.kinematics, runner.limits)
    with pytest.raises(LimitViolation) as refused:
        next(probe.procedure(runner.target_pose, runner.measured[3]))
    assert {e.kind for e in refused.value.events} == {LimitKind.DISPLACEMENT}
    assert runner.activity is None and runner.time_s == time_s and list(runner.command) == command
    assert not runner.limits.latched                        # a refusal, not a trip


def test_a_force_bound_that_could_load_the_box_beyond_its_load_limits_is_refused():
    runner = _box("rc-pier")
    band = runner.limits.load.upper[2]
    probe = StiffnessProbe(runner.kinematics, runner.limits,
                           StiffnessProbeSettings(max_load_change=(1000.0, 1000.0, 1.5 * band, 50.0, 50.0, 50.0)))
    with pytest.raises(LimitViolation) as refused:
        probe.check(runner.target_pose, runner.measured[3])
    assert {(e.kind, e.channel) for e in refused.value.events} == {(LimitKind.LOAD, "z")}


def test_with_no_specimen_every_dof_is_too_soft_and_the_result_not_usable():
    measurement = measure_stiffness(_box("none"),
                                    StiffnessProbeSettings(ramp=RampHoldSettings(ramp_time_s=0.3, hold_time_s=0.2)))
    assert not measurement.usable and not measurement.to_dict()["converged"]
    soft = [w for w in measurement.warnings if "too soft" in w]
    assert len(soft) == 6 and soft[0].startswith("x: too soft")
    assert any("cannot start from it" in w for w in measurement.warnings)


def test_a_very_stiff_dof_is_reported_as_beyond_the_displacement_resolution():
    # a load bound of 100 N leaves the welded column's 125 kN/mm axis a ~1 µm probe
    settings = StiffnessProbeSettings(max_load_change=(1000.0, 1000.0, 100.0, 50.0, 50.0, 50.0),
                                      ramp=RampHoldSettings(ramp_time_s=0.3, hold_time_s=0.2))
    measurement = measure_stiffness(_box("linear-beam-column"), settings)
    stiff = [w for w in measurement.warnings if "too stiff" in w]
    assert len(stiff) == 1 and stiff[0].startswith("z: too stiff")


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="positive"):
        StiffnessProbeSettings(amplitude=(1e-4, 1e-4, 0.0, 0.01, 0.01, 0.01))
    with pytest.raises(ValueError):
        StiffnessProbeSettings(first_fraction=0.0)
    with pytest.raises(ValueError):
        StiffnessProbeSettings(load_cell_noise_n=float("nan"))
