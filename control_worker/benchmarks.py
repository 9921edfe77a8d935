"""Benchmarks of the control core, each returning a dict of figures.

``kinematics``: warm-started forward kinematics against the baseline a user
would otherwise write (``scipy.optimize.fsolve`` on Eq. 4.9), and vectorised
inverse throughput. ``sim``: simulated box + ramp-hold controller ticks per
second on the virtual clock. Figures are wall-clock on this machine; run them
on a quiet machine.
"""

from __future__ import annotations

import time

import numpy as np

from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.scenarios import start_box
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


def kinematics(calls: int = 20_000, fsolve_calls: int = 2_000, batch: int = 100_000) -> dict:
    from scipy.optimize import fsolve

    kin = Kinematics(preset("fifth-scale-left"))
    path = _stroke_path(kin, calls)
    kin.forward(path[0], guess=np.zeros(6))
    start = time.perf_counter()
    for strokes in path:
        kin.forward(strokes)
    fk_us = (time.perf_counter() - start) / calls * 1e6

    guess = np.zeros(6)
    l0 = kin.l0
    start = time.perf_counter()
    worst = 0.0
    for strokes in path[:fsolve_calls]:
        target = np.asarray(strokes) + l0
        guess = fsolve(lambda u, target=target: kin.lengths(u) - target, guess, xtol=1e-12)
        worst = max(worst, float(np.max(np.abs(kin.lengths(guess) - target))))
    fsolve_us = (time.perf_counter() - start) / fsolve_calls * 1e6

    poses = np.random.default_rng(1).uniform(-1, 1, (batch, 6)) * [0.02, 0.01, 0.01, 0.05, 0.05, 0.05]
    start = time.perf_counter()
    kin.inverse_many(poses)
    batch_rate = batch / (time.perf_counter() - start)
    return {"fk_us_per_call": round(fk_us, 2), "fsolve_us_per_call": round(fsolve_us, 1),
            "speedup_vs_fsolve": round(fsolve_us / fk_us, 1),
            "fsolve_worst_residual_m": worst, "batch_poses_per_s": round(batch_rate)}


def sim(ticks: int = 30_000) -> dict:
    """Ramp-hold steps on the welded aluminium column until ``ticks`` ticks have run."""
    settings = RampHoldSettings(ramp_time_s=1.0, hold_time_s=0.5)
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column")), settings)
    first = runner.tick_count
    target = np.zeros(6)
    start = time.perf_counter()
    step = 0
    while runner.tick_count - first < ticks:
        step += 1
        target[0] = 0.002 * (1 if step % 2 else -1)
        runner.run_step(target)
    elapsed = time.perf_counter() - start
    done = runner.tick_count - first
    return {"ticks_per_s": round(done / elapsed), "ticks": done, "steps": step,
            "real_time_factor_at_1khz": round(done / elapsed / 1000.0, 1)}


BENCHMARKS = {"kinematics": kinematics, "sim": sim}
