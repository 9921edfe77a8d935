"""Benchmarks of the control core, each returning a dict of figures.

``kinematics``: warm-started forward kinematics against the baseline a user
would otherwise write (``scipy.optimize.fsolve`` on Eq. 4.9), and vectorised
inverse throughput. ``sim``: simulated box + ramp-hold controller ticks per
second on the virtual clock. ``mixed_mode``: load iterations on the RC pier
protocol (§5.3.3). Figures are wall-clock on this machine; run them
on a quiet machine.
"""

from __future__ import annotations

import time

import numpy as np

from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.scenarios import run_scenario, scenario, start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel


def _stroke_path(kin: Kinematics, count: int, seed: int = 0) -> list[list[float]]:
    """Strokes of a slow platform motion sampled at 1 kHz, with LVDT-like noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(count) * 1e-3
    poses = np.zeros((count, 6))
    poses[:, 0] = 0.02 * np.sin(2 * np.pi * 0.2 * t)
    poses[:, 1] = 0.01 * np.sin(2 * np.pi * 0.13 * t)
    poses[:, 4] = 0.02 * np.sin(2 * np.pi * 0.1 * t)
    strokes = kin.inverse_many(poses) + rng.normal(0.0, 1.5e-6, (count, 6))
    return strokes.tolist()


def _best_of(repeats: int, run) -> float:
    """Smallest wall time of ``repeats`` runs (s): the least disturbed by other load."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        best = min(best, time.perf_counter() - start)
    return best


def kinematics(calls: int = 10_000, fsolve_calls: int = 1_000, batch: int = 100_000,
               repeats: int = 5) -> dict:
    import warnings

    from scipy.optimize import fsolve

    kin = Kinematics(preset("fifth-scale-left"))
    path = _stroke_path(kin, calls)

    def warm_calls():
        kin.forward(path[0], guess=np.zeros(6))
        for strokes in path:
            kin.forward(strokes)

    fk_us = _best_of(repeats, warm_calls) / calls * 1e6

    worst = [0.0]

    def fsolve_calls_():
        guess = np.zeros(6)
        for strokes in path[:fsolve_calls]:
            target = np.asarray(strokes) + kin.l0
            guess = fsolve(lambda u, target=target: kin.lengths(u) - target, guess, xtol=1e-12)
            worst[0] = max(worst[0], float(np.max(np.abs(kin.lengths(guess) - target))))

    with warnings.catch_warnings():
        # At 1e-12 fsolve often reports slow progress: it is at round-off already.
        warnings.simplefilter("ignore", RuntimeWarning)
        fsolve_us = _best_of(repeats, fsolve_calls_) / fsolve_calls * 1e6

    poses = np.random.default_rng(1).uniform(-1, 1, (batch, 6)) * [0.02, 0.01, 0.01, 0.05, 0.05, 0.05]
    batch_rate = batch / _best_of(repeats, lambda: kin.inverse_many(poses))
    return {"fk_us_per_call": round(fk_us, 2), "fsolve_us_per_call": round(fsolve_us, 1),
            "speedup_vs_fsolve": round(fsolve_us / fk_us, 1),
            "fsolve_worst_residual_m": worst[0], "batch_poses_per_s": round(batch_rate)}


def sim(ticks: int = 10_000, repeats: int = 3) -> dict:
    """Ramp-hold steps on the welded aluminium column: ticks per second of the
    simulated box and the controller together, best of ``repeats`` runs."""
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5)
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")), settings)
    target = np.zeros(6)
    best, total = 0.0, 0
    for _ in range(repeats):
        first, start = runner.tick_count, time.perf_counter()
        while runner.tick_count - first < ticks:
            target[0] = -target[0] if target[0] else 0.002
            runner.run_step(target)
        done = runner.tick_count - first
        total += done
        best = max(best, done / (time.perf_counter() - start))
    return {"ticks_per_s": round(best), "ticks": total,
            "real_time_factor_at_1khz": round(best / 1000.0, 1)}


def mixed_mode(scenario_name: str = "rc-pier-lateral-axial") -> dict:
    """The RC pier protocol of Fig. 5.13: load iterations per step and the worst
    |load error| / tolerance over the steps (≤ 1 when every step converged)."""
    chosen = scenario(scenario_name)
    start = time.perf_counter()
    steps = run_scenario(scenario_name)
    elapsed = time.perf_counter() - start
    iterations = [s.iterations for s in steps]
    tolerance = np.array(chosen.mixed.load_tolerance)
    ratio = max(float(np.max(np.abs(s.load_error) / tolerance)) for s in steps)
    return {"mean_iterations": round(float(np.mean(iterations)), 2),
            "max_iterations": max(iterations), "max_load_error_ratio": round(ratio, 3),
            "steps": len(steps), "ramps": sum(len(s.ramps) for s in steps),
            "wall_s": round(elapsed, 1)}


BENCHMARKS = {"kinematics": kinematics, "sim": sim, "mixed_mode": mixed_mode}
