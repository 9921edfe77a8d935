"""A viscous damper in parallel with the specimen: a rate-dependent specimen.

The damper adds F = c·|v|^α·sign(v) per DOF from the platform's velocity at the
control point (``config.DamperModel``, ``specimens.ParallelDamper``). It is
measured here as a lab would: the load cells with and without it on the same
motion, against the velocity of the pose the LVDTs give. The force comes from
the last tick's velocity (explicit), stable up to ``STABLE_DAMPING``.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from control_worker.control.function_generator import FunctionSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.hardware.daq import Pressure
from control_worker.scenarios import start_box
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import (STABLE_DAMPING, DamperModel, SimulatedBoxConfig,
                                              SpecimenModel)
from control_worker.simulation.specimens import LinearBeamColumn, ParallelDamper

SETTINGS = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.5)
SINE_X = FunctionSettings(amplitude=(0.002, 0, 0, 0, 0, 0), frequency_hz=1.0, cycles=2)
HALF_SPAN = 10          # ticks each side of the central difference (20 ms)


def _config(kind="linear-beam-column", damper: DamperModel | None = None, seed=3) -> SimulatedBoxConfig:
    return SimulatedBoxConfig(specimen=SpecimenModel(kind=kind, damper=damper), seed=seed)


def _sine_record(config: SimulatedBoxConfig, settings: FunctionSettings = SINE_X, hold_ticks: int = 0):
    """A function-generator motion on a fresh box, then ``hold_ticks`` of hold:
    (runner, poses, loads, forces, damper forces) per tick (the damper's zero without one)."""
    runner = start_box(config, SETTINGS)
    specimen = runner.daq.box.specimen
    runner.start_function(settings)
    poses, loads, forces, damper = [], [], [], []
    while runner.activity is not None or hold_ticks > 0:
        hold_ticks -= runner.activity is None
        runner._advance()
        strokes, tick_forces, pose, tick_loads = runner.measured
        poses.append(pose)
        loads.append(tick_loads)
        forces.append(tick_forces)
        damper.append(getattr(specimen, "damper_force", np.zeros(6)).copy())
    return runner, np.array(poses), np.array(loads), np.array(forces), np.array(damper)


def _fitted_damping(config_damped: SimulatedBoxConfig, exponents) -> list[tuple[float, float]]:
    """Per exponent α: c fitted to Fx(damped) − Fx(undamped) − K·Δpose against
    |v|^α·sign(v) of the measured pose (central differences) past the motion's
    first 0.2 s, and the fit's rms residual over the rms damper force."""
    _, poses, loads, _, _ = _sine_record(config_damped)
    _, poses0, loads0, _, _ = _sine_record(_config())
    stiffness = LinearBeamColumn().elastic_stiffness()
    damper_fx = (loads - loads0)[:, 0] - (poses - poses0) @ stiffness[0]
    velocity = (poses[2 * HALF_SPAN:, 0] - poses[:-2 * HALF_SPAN, 0]) / (2 * HALF_SPAN * 1e-3)
    damper_fx = damper_fx[HALF_SPAN:-HALF_SPAN][200:]
    fits = []
    for exponent in exponents:
        shape = (np.abs(velocity) ** exponent * np.sign(velocity))[200:]
        c = float(damper_fx @ shape / (shape @ shape))
        fits.append((c, float(np.std(damper_fx - c * shape) / np.std(damper_fx))))
    return fits


def test_the_damper_force_is_c_times_the_measured_velocity():
    damping = 40e3
    [(fitted, residual)] = _fitted_damping(_config(damper=DamperModel(damping=(damping, 0, 0, 0, 0, 0))), [1.0])
    assert fitted == pytest.approx(damping, rel=0.03)
    assert residual < 0.05


def test_a_nonlinear_damper_follows_its_exponent():
    # α = 0.5 near the largest c its tangent allows: 1.5 kN·(s/m)^0.5, 170 N at 12.6 mm/s.
    damping = 1500.0
    config = _config(damper=DamperModel(damping=(damping, 0, 0, 0, 0, 0), exponent=0.5))
    (fitted, residual), (_, linear_residual) = _fitted_damping(config, [0.5, 1.0])
    assert fitted == pytest.approx(damping, rel=0.03)
    # The shape is the exponent's: a linear law leaves a residual several times larger.
    assert residual < 0.05 and linear_residual > 3 * residual


def test_zero_damping_is_no_damper_tick_for_tick():
    _, poses0, _, forces0, _ = _sine_record(_config(kind="rc-pier"))
    _, poses, _, forces, _ = _sine_record(_config(kind="rc-pier", damper=DamperModel()))
    np.testing.assert_array_equal(forces, forces0)
    np.testing.assert_array_equal(poses, poses0)


def test_a_hold_carries_no_damper_force():
    """Ramp-hold: the ramp's loads carry the damper, the hold's the static force only."""
    target = np.array([0.002, 0, 0, 0, 0, 0])
    damped = start_box(_config(damper=DamperModel(damping=(40e3, 0, 0, 0, 0, 0))), SETTINGS)
    plain = start_box(_config(), SETTINGS)
    stiffness_x = LinearBeamColumn().elastic_stiffness()[0]
    for runner in (damped, plain):
        runner.start_step(runner.target_pose + target)
    ramp_damper_fx = []
    while damped.activity is not None or plain.activity is not None:
        damped._advance()
        plain._advance()
        (_, _, pose, loads), (_, _, pose0, loads0) = damped.measured, plain.measured
        ramp_damper_fx.append(loads[0] - loads0[0] - stiffness_x @ (np.asarray(pose) - pose0))
    result, reference = damped.last_result, plain.last_result
    # 2 mm in 0.5 s: ~4 mm/s on the ramp, ~160 N.
    assert max(ramp_damper_fx) > 100.0
    assert abs(damped.daq.box.specimen.damper_force[0]) < 1.0
    static = stiffness_x @ (result.measured - reference.measured)
    assert result.loads[0] - reference.loads[0] - static == pytest.approx(0.0, abs=3.0)


@pytest.mark.parametrize("kind", ["rc-pier", "linear-beam-column"])
@pytest.mark.parametrize("exponent", [1.0, 0.5])
def test_the_box_is_stable_at_the_top_of_the_safe_range(kind, exponent):
    """Every DOF damped at its bound (the tangent at ``STABLE_DAMPING`` within the
    speed range), a sine in x, z and ry, then a hold: no chatter, no trip."""
    low, high = np.array((1e-3,) * 3 + (4e-3,) * 3), np.array((0.05,) * 3 + (0.2,) * 3)
    slope = max(1.0, exponent) * np.maximum(low ** (exponent - 1), high ** (exponent - 1))
    damping = tuple(0.999 * np.array(STABLE_DAMPING) / slope)
    config = _config(kind, DamperModel(damping=damping, exponent=exponent))
    motion = FunctionSettings(amplitude=(0.002, 0, 0.0002, 0, 0.004, 0), frequency_hz=1.0, cycles=2)
    _, _, loads, _, damper = _sine_record(config, motion, hold_ticks=500)
    assert np.isfinite(loads).all() and np.abs(loads[:, :3]).max() < 10e3
    # Chatter: the damper force's second difference tick to tick (a smooth 1 Hz
    # force of 2 kN has 0.1 N), over the motion and the hold after it.
    chatter = np.abs(np.diff(damper, 2, axis=0)).max(axis=0)
    assert (chatter[:3] < 30.0).all() and (chatter[3:] < 3.0).all(), chatter
    assert np.abs(damper[-1][:3]).max() < 5.0 and np.abs(damper[-1][3:]).max() < 0.5


def test_past_twice_its_bound_the_explicit_damper_diverges():
    """Why the bound: the welded column's stiff z mode with 2.5 × STABLE_DAMPING in z."""
    box = SimulatedBox(_config())
    box.specimen = ParallelDamper(box.specimen, (0, 0, 2.5 * STABLE_DAMPING[2], 0, 0, 0))
    box.set_pressure(Pressure.HIGH)
    box.command(box.read_strokes())
    for _ in range(1000):
        box.advance(1e-3)
    assert np.abs(box.specimen.damper_force[2]) > 1e4


# ---- the configuration ---------------------------------------------------------------------
@pytest.mark.parametrize("fields, message", [
    ({"damping": (0, 0, -1.0, 0, 0, 0)}, "damping must be >= 0"),
    ({"damping": (0, float("nan"), 0, 0, 0, 0)}, "finite number"),
    ({"damping": (float("inf"), 0, 0, 0, 0, 0)}, "finite number"),
    ({"damping": (1.0, 2.0)}, "damping.5\n  Field required"),
    ({"exponent": 0.1}, "greater than or equal to 0.2"),
    ({"exponent": 2.5}, "less than or equal to 2"),
    ({"exponent": float("nan")}, "finite number"),
    ({"damping": (60e3, 0, 0, 0, 0, 0)}, "damping 60000 in x .* above the 50000"),
    ({"damping": (0, 0, 0, 0, 0, 2000.0), "exponent": 0.5}, "in rz at exponent 0.5"),
    ({"viscosity": 1.0}, "Extra inputs are not permitted"),
])
def test_the_config_refuses_a_bad_damper(fields, message):
    with pytest.raises(ValidationError, match=message):
        DamperModel(**fields)


def test_a_specimen_refuses_an_unknown_damper_key():
    with pytest.raises(ValidationError, match="Extra inputs"):
        SpecimenModel.model_validate({"kind": "rc-pier", "damper": {"damping": [0] * 6, "alpha": 1}})
    assert SpecimenModel().damper is None
    assert SimulatedBox(_config(damper=DamperModel())).specimen.damping.tolist() == [0.0] * 6


@pytest.mark.parametrize("damping, exponent", [((0, 0, -1, 0, 0, 0), 1.0), ((0,) * 5, 1.0),
                                               ((0,) * 6, 0.1), ((0,) * 6, float("nan"))])
def test_parallel_damper_refuses_bad_values(damping, exponent):
    with pytest.raises(ValueError):
        ParallelDamper(LinearBeamColumn(), damping, exponent)


def test_parallel_damper_velocity_and_reset():
    damper = ParallelDamper(LinearBeamColumn(), (1e4, 0, 0, 0, 0, 0))
    stiffness = damper.elastic_stiffness()
    u = np.array([1e-4, 0, 0, 0, 0, 0])
    # The first call has v = 0; then v = Δu/dt.
    np.testing.assert_allclose(damper.respond_over(u, 1e-3), stiffness @ u)
    np.testing.assert_allclose(damper.respond_over(2 * u, 1e-3), stiffness @ (2 * u) + [1e3, 0, 0, 0, 0, 0])
    # respond and peek keep the last damper force; peek changes nothing.
    np.testing.assert_allclose(damper.peek(u), stiffness @ u + damper.damper_force)
    np.testing.assert_allclose(damper.respond(2 * u), stiffness @ (2 * u) + [1e3, 0, 0, 0, 0, 0])
    damper.reset()
    np.testing.assert_array_equal(damper.damper_force, np.zeros(6))
    np.testing.assert_allclose(damper.respond_over(3 * u, 1e-3), stiffness @ (3 * u))
    with pytest.raises(ValueError, match="> 0 s"):
        damper.respond_over(u, 0.0)


def test_a_damped_box_refuses_ticks_longer_than_its_bounds_hold_for():
    """At 500 Hz the damper at its bound diverges: the tick is refused, the box unchanged."""
    box = SimulatedBox(_config(damper=DamperModel(damping=STABLE_DAMPING)))
    pose, time_s = box.pose.copy(), box.time_s
    with pytest.raises(ValueError, match="at most 1 ms"):
        box.advance(2e-3)
    np.testing.assert_array_equal(box.pose, pose)
    assert box.time_s == time_s
    box.advance(1e-3)                                     # 1 kHz is fine
    SimulatedBox(_config(damper=DamperModel())).advance(2e-3)   # and no damping at any tick
