"""Ramp-hold at its edges: each phase change, bound and average exactly where it turns over.

Pure unit tests of :class:`~control_worker.control.ramp_hold.RampHoldStep` on
binary-exact times (multiples of 1/8 s), written to kill the mutants
``make mutate`` found surviving (docs/mutation-testing.md).
"""

from __future__ import annotations

import math

import pytest
from pydantic import ValidationError

from control_worker.control.ramp_hold import (DEFAULT_TOLERANCE_M, ConvergenceTimeout, Phase,
                                              RampHoldSettings, RampHoldStep)

ZERO = [0.0] * 6
TARGET = [0.001] * 6


def _step(settings: RampHoldSettings, previous=ZERO, target=TARGET, integrator=ZERO,
          capacity=None, start_s: float = 0.0) -> RampHoldStep:
    return RampHoldStep(previous, target, integrator, settings, start_s, force_capacity_n=capacity)


# ---- settings --------------------------------------------------------------------------
def test_defaults_are_the_documented_procedure():
    s = RampHoldSettings()
    assert (s.ramp_time_s, s.hold_time_s, s.integrator, s.integrator_gain_per_s) == (3.0, 3.0, True, 3.0)
    assert s.tolerance_m == DEFAULT_TOLERANCE_M == (2e-5, 2e-5, 1e-5, 1e-5, 1e-5, 1e-5)  # §5.2.3
    assert (s.convergence_timeout_s, s.settle_window, s.integrator_limit_m) == (30.0, 20, 2e-3)
    assert (s.saturation_error_m, s.force_fraction) == (1e-3, 0.95)


@pytest.mark.parametrize("field, refused, accepted", [
    ("ramp_time_s", 0.0, 0.5), ("hold_time_s", -0.125, 0.0),
    ("integrator_gain_per_s", 0.0, 0.5), ("integrator_gain_per_s", 50.5, 50.0),
    ("convergence_timeout_s", 0.0, 0.5), ("settle_window", 0, 1), ("settle_window", 1001, 1000),
    ("integrator_limit_m", 0.0, 0.5e-3), ("integrator_limit_m", 0.0101, 0.01),
    ("saturation_error_m", 0.0, 0.5e-3), ("force_fraction", 0.0, 0.5), ("force_fraction", 1.01, 1.0),
    ("tolerance_m", (1e-5,) * 5 + (0.0,), (0.5e-5,) * 6),
])
def test_settings_bounds(field, refused, accepted):
    with pytest.raises(ValidationError):
        RampHoldSettings(**{field: refused})
    assert getattr(RampHoldSettings(**{field: accepted}), field) == accepted


def test_settings_refuse_unknown_fields_and_are_frozen():
    with pytest.raises(ValidationError):
        RampHoldSettings(ramp_s=1.0)
    with pytest.raises(ValidationError):
        RampHoldSettings(ramp_time_s=math.inf)
    with pytest.raises(ValidationError, match="stroke tolerances must be positive"):
        RampHoldSettings(tolerance_m=(-1e-5,) * 6)


# ---- ramp (Eqs. 5.1-5.2) ---------------------------------------------------------------------
def test_step_starts_at_the_last_target_plus_the_integrator_constant():
    step = _step(RampHoldSettings(), previous=[-0.001] * 6, integrator=[2e-4] * 6)
    assert step.command == pytest.approx([-0.0008] * 6, abs=1e-18)
    assert (step.phase, step.done, step.ramp_fraction, step.iterations, step.converged) == (
        Phase.RAMP, False, 0.0, 0, False)


def test_ramp_from_a_nonzero_previous_target():
    """Half span and middle from both targets: (N − P)/2 and (N + P)/2 (Eq. 5.1)."""
    settings = RampHoldSettings(ramp_time_s=1.0)
    step = _step(settings, previous=[-0.001] * 6, target=[0.003] * 6, integrator=[1e-4] * 6, start_s=2.0)
    for t, fraction in ((2.0, 0.0), (2.25, 0.5 - 0.5 * math.sqrt(0.5)), (2.5, 0.5),
                        (2.75, 0.5 + 0.5 * math.sqrt(0.5))):
        command = step.update(t, ZERO, ZERO)
        assert step.ramp_fraction == pytest.approx(fraction, abs=1e-15)
        assert command == pytest.approx([-0.001 + 0.004 * fraction + 1e-4] * 6, abs=1e-15)
        assert step.phase is Phase.RAMP


def test_ramp_ends_exactly_at_its_time():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5, integrator=False)
    step = _step(settings, integrator=[1e-4] * 6)
    step.update(0.875, ZERO, ZERO)
    assert step.phase is Phase.RAMP
    command = step.update(1.0, ZERO, ZERO)
    assert step.phase is Phase.HOLD and step.ramp_fraction == 1.0
    assert command == pytest.approx([0.0011] * 6, abs=1e-18)


# ---- convergence (Eqs. 5.3-5.5) ----------------------------------------------------------
def test_integrator_uses_the_time_since_its_last_update():
    settings = RampHoldSettings(ramp_time_s=1.0, integrator_gain_per_s=2.0, convergence_timeout_s=10.0)
    step = _step(settings)
    step.update(1.0, ZERO, ZERO)                                       # ramp over: Δt counts from 1 s
    short = [0.0005] * 6                                               # 0.5 mm short
    step.update(1.25, short, ZERO)                                     # 2 · 0.5 mm · 0.25 s
    assert step.integrator == pytest.approx([2.5e-4] * 6, rel=1e-12)
    step.update(1.375, short, ZERO)                                    # + 2 · 0.5 mm · 0.125 s
    assert step.integrator == pytest.approx([3.75e-4] * 6, rel=1e-12)
    assert step.command == pytest.approx([0.001375] * 6, rel=1e-12)   # Eq. (5.5)
    assert step.iterations == 3                                        # the ramp's last tick counts


@pytest.mark.parametrize("measured", [0.0005, 0.0015])       # short: δl^i grows; long: it falls
def test_integrator_clamp_is_about_the_steps_starting_constant(measured):
    start = 5e-4
    settings = RampHoldSettings(ramp_time_s=1.0, integrator_gain_per_s=50.0, integrator_limit_m=1e-4,
                                saturation_error_m=0.01, convergence_timeout_s=100.0)
    step = _step(settings, integrator=[start] * 6)
    step.update(1.0, ZERO, ZERO)
    for k in range(1, 41):
        step.update(1.0 + k / 8, [measured] * 6, ZERO)
    expected = start + 1e-4 if measured < 0.001 else start - 1e-4
    assert step.integrator == pytest.approx([expected] * 6, rel=1e-12)


def test_valve_error_on_the_saturation_bound_still_integrates():
    settings = RampHoldSettings(ramp_time_s=1.0, saturation_error_m=0.0005, convergence_timeout_s=10.0)
    step = _step(settings)
    step.update(1.0, [0.0005] * 6, ZERO)          # |0.001 − 0.0005| = 0.0005: on the bound
    assert (step.iterations, step.windup_ticks) == (1, 0)
    step.update(1.125, [0.0004] * 6, ZERO)        # beyond it: saturated
    assert (step.iterations, step.windup_ticks) == (1, 1)


def test_force_on_its_fraction_of_capacity_stops_the_integrator():
    settings = RampHoldSettings(ramp_time_s=1.0, force_fraction=0.5, convergence_timeout_s=10.0)
    step = _step(settings, capacity=[4000.0] * 6)
    step.update(1.0, [0.0009] * 6, [1999.0] + [0.0] * 5)      # below 0.5 · 4 kN: integrates
    assert (step.iterations, step.windup_ticks) == (1, 0)
    step.update(1.125, [0.0009] * 6, [0.0] * 5 + [-2000.0])   # on it: stops
    assert (step.iterations, step.windup_ticks) == (1, 1)
    step.update(1.25, [0.0009] * 6, [0.0] * 5 + [2000.0])
    assert (step.iterations, step.windup_ticks) == (1, 2)
    free = _step(settings)                                     # no capacity: no force test
    free.update(1.0, [0.0009] * 6, [1e9] * 6)
    assert (free.iterations, free.windup_ticks) == (1, 0)


def test_convergence_needs_a_full_window_whose_mean_is_within_tolerance():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=1.0, settle_window=2, convergence_timeout_s=10.0)
    step = _step(settings)
    far = [0.001 - 1e-4] * 6
    step.update(1.0, TARGET, ZERO)                  # one reading in the window: not yet
    assert step.phase is Phase.CONVERGE
    step.update(1.125, far, ZERO)                   # mean 50 µm off
    assert step.phase is Phase.CONVERGE
    step.update(1.25, TARGET, ZERO)                 # mean of (far, on target): still 50 µm off
    assert step.phase is Phase.CONVERGE
    step.update(1.375, TARGET, ZERO)                # far has left the window
    assert step.phase is Phase.HOLD and step.converged
    assert step.convergence_time_s == 0.375


def test_tolerance_is_per_actuator_and_inclusive():
    tolerance = (2.5e-4, 2.5e-4, 1.25e-4, 1.25e-4, 1.25e-4, 1.25e-4)
    settings = RampHoldSettings(ramp_time_s=1.0, settle_window=1, tolerance_m=tolerance,
                                convergence_timeout_s=10.0)
    step = _step(settings, target=[0.0] * 6)
    step.update(1.0, [2.5e-4, -2.5e-4, 1.25e-4, 0.0, 0.0, 2.5e-4], ZERO)    # Z3 beyond its own
    assert step.phase is Phase.CONVERGE
    step.update(1.125, [2.5e-4, -2.5e-4, 1.25e-4, 0.0, 0.0, -1.25e-4], ZERO)  # all on or within
    assert step.phase is Phase.HOLD


def test_convergence_times_out_after_its_time_with_the_worst_error():
    settings = RampHoldSettings(ramp_time_s=1.0, settle_window=1, convergence_timeout_s=0.5,
                                integrator_gain_per_s=0.5)
    step = _step(settings)
    strokes = [0.001, 0.001, 0.0, 0.001, 0.00075, 0.001]
    step.update(1.0, strokes, ZERO)
    step.update(1.5, strokes, ZERO)                 # exactly the timeout: not yet
    assert step.phase is Phase.CONVERGE
    with pytest.raises(ConvergenceTimeout, match=r"after 0\.5 s \(worst error 1\.0000 mm\)"):
        step.update(1.625, strokes, ZERO)
    assert step.phase is Phase.FAILED and not step.converged


# ---- hold (Eq. 5.6) ----------------------------------------------------------------------
def test_hold_keeps_the_command_and_averages_over_its_time():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.25, integrator=False)
    step = _step(settings, integrator=[1e-4] * 6)
    forces = [[10.0] * 6, [20.0] * 6, [60.0] * 6]
    strokes = [[0.001] * 6, [0.002] * 6, [0.003] * 6]
    for k, t in enumerate((1.0, 1.125)):
        assert step.update(t, strokes[k], forces[k]) == pytest.approx([0.0011] * 6, abs=1e-18)
        assert step.phase is Phase.HOLD and not step.done
    step.update(1.25, strokes[2], forces[2])          # 0.25 s after the hold began: done
    assert step.phase is Phase.DONE and step.done
    mean_strokes, mean_forces = step.hold_means()
    assert mean_strokes == pytest.approx([0.002] * 6, rel=1e-12) and mean_forces == pytest.approx([30.0] * 6)
    assert step.update(1.375, [9.0] * 6, [9.0] * 6) == pytest.approx([0.0011] * 6, abs=1e-18)


def test_a_zero_hold_keeps_the_one_reading_it_took():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.0, integrator=False)
    step = _step(settings)
    assert step.hold_means() == ([0.0] * 6, [0.0] * 6)          # nothing held yet
    step.update(1.0, [0.001] * 6, [5.0] * 6)
    assert step.done
    assert step.hold_means() == ([0.001] * 6, [5.0] * 6)


def test_converged_step_holds_from_the_tick_it_converged():
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.25, settle_window=1, convergence_timeout_s=10.0)
    step = _step(settings)
    step.update(1.0, [0.0009] * 6, ZERO)
    step.update(1.125, TARGET, [7.0] * 6)             # converges: this reading is the hold's first
    assert step.phase is Phase.HOLD and step.convergence_time_s == 0.125
    step.update(1.25, TARGET, [9.0] * 6)
    assert step.phase is Phase.HOLD
    step.update(1.375, TARGET, [11.0] * 6)
    assert step.done and step.hold_means()[1] == pytest.approx([9.0] * 6)


def test_an_odd_window_settles_on_steady_readings():
    """Halves of a window of three: the oldest reading against the newest (the middle in neither)."""
    settings = RampHoldSettings(ramp_time_s=1.0, settle_window=3, convergence_timeout_s=10.0)
    step = _step(settings)
    for t in (1.0, 1.125, 1.25):
        step.update(t, TARGET, ZERO)
    assert step.phase is Phase.HOLD and step.converged
