"""``lbcb-om bench --only mixed_mode`` gives the same figures on every run of one commit.

Its figures are of the virtual clock and a seeded plant: a second run in the same process (the
compiled kernels' state, the interpreter's caches and the machine's load all different by then)
must give them bit for bit; only ``wall_s`` is the wall clock's.
"""

from __future__ import annotations

from control_worker.benchmarks import mixed_mode

#: Enough of the protocol to reach the steps that need iterative ramps (the first few load
#: steps converge in the directional ramp alone).
STEPS = 12


def _virtual(figures: dict) -> dict:
    return {key: value for key, value in figures.items() if key != "wall_s"}


def test_two_runs_give_the_same_figures():
    first, second = mixed_mode(steps=STEPS), mixed_mode(steps=STEPS)
    assert first["steps"] == STEPS
    assert first["ramps"] > STEPS                      # some steps iterated: there was something to vary
    assert _virtual(first) == _virtual(second)


def test_the_whole_protocol_meets_the_iteration_targets():
    # Fig. 5.13's protocol: at most 1.3 iterative ramps a step on average and 3 at worst (one
    # step took 4 while the iterative ramps stopped the Z pistons within 10 µm: see mixed_mode's
    # MixedModeSettings.iterative), every step converged.
    figures = mixed_mode()
    assert figures["steps"] == 49 and figures["max_load_error_ratio"] <= 1.0
    assert figures["mean_iterations"] <= figures["target_mean_iterations"]
    assert figures["max_iterations"] <= figures["target_max_iterations"], figures
    assert figures["meets_targets"]
