"""A ramp-hold step is converged only once the pistons have settled within
tolerance (Eq. 5.3 on a window mean, and the window's halves agreeing), so the
hold the step reports sits within tolerance of the target.

Found in review: a piston still moving through the target passed
the window-mean test for a moment; declared converged there, it went on past
the target and held 1.5 tolerances off (3 mm step, 0.1 s ramp, 2.6 with a 1 ms
ramp) while the step said ``converged``.
"""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.control.ramp_hold import Phase, RampHoldSettings, RampHoldStep
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

EMPTY = SimulatedBoxConfig(specimen=SpecimenModel(kind="none"))
TOLERANCE_M = np.array(RampHoldSettings().tolerance_m)


# 0.095 s: about the shortest ramp a 3 mm step may have at the rated 50 mm/s (π/2 · 3 mm / T_R);
# the 1 ms ramp this once ran (the step arriving as a slope at the per-tick cap) is
# now refused before motion.
@pytest.mark.parametrize("ramp_time_s", [0.095, 0.1, 0.5])
def test_a_converged_step_holds_within_tolerance_of_its_target(ramp_time_s):
    settings = RampHoldSettings(ramp_time_s=ramp_time_s, hold_time_s=0.5)
    runner = start_box(EMPTY, settings)
    target = np.array(runner.measured[0], dtype=float)
    target[:2] += 0.003                                   # X1, X2 by 3 mm
    result = runner.run_stroke_step(target)
    assert result.converged
    error_over_tolerance = np.abs(np.asarray(result.strokes) - target) / TOLERANCE_M
    assert error_over_tolerance.max() <= 1.0, np.round(error_over_tolerance, 2)


def test_a_piston_moving_through_the_target_is_not_converged():
    """Readings sweeping through the target at 2 mm/s: the window's mean lands
    on the target while the piston is still moving; no convergence until it stops."""
    settings = RampHoldSettings(ramp_time_s=0.01, hold_time_s=0.1, settle_window=20)
    target = [0.001] + [0.0] * 5
    step = RampHoldStep([0.0] * 6, target, [0.0] * 6, settings, start_time_s=0.0)
    dt, speed = 1e-3, 2e-3
    time_s, position = 0.0, 0.0
    while time_s < 0.01:                                  # the ramp
        time_s += dt
        step.update(time_s, [0.0] * 6, [0.0] * 6)
    sweep_start = time_s
    while position < 0.0011:                              # 0.1 mm past the target, still moving
        time_s += dt
        position = speed * (time_s - sweep_start)
        step.update(time_s, [position] + [0.0] * 5, [0.0] * 6)
        assert step.phase is Phase.CONVERGE, f"converged at {position * 1e3:.4f} mm, moving"
    for _ in range(40):                                   # stopped at the target
        time_s += dt
        step.update(time_s, target, [0.0] * 6)
    assert step.converged and step.phase is Phase.HOLD
