"""Benchmarks of the control core, each returning a dict of figures.

``kinematics``: warm-started forward kinematics (compiled, and on the
plain-Python reference) against the baseline a user would otherwise write
(``scipy.optimize.fsolve`` on Eq. 4.9), and vectorised inverse throughput.
``sim``: simulated box + ramp-hold controller ticks per second on the
virtual clock. ``mixed_mode``: load iterations on the RC pier
protocol (§5.3.3). ``specimens``: the cost of one ``respond()`` of each
nonlinear specimen model. Figures are wall-clock on this machine; run them
on a quiet machine.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from control_worker import compiled
from control_worker.benchmark_conditions import require
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.scenarios import iter_scenario, scenario, start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.plant_process import stop as stop_plant
from control_worker.simulation.specimens import make_specimen
from control_worker.worker.clock import RealtimeClock, TimingStats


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


def _kernels() -> str:
    """Which per-tick kernels the figures are of (decision 002)."""
    return "compiled" if compiled.kernel("KinematicsCore") is not None else "python"


@contextlib.contextmanager
def _references():
    """Objects made inside run on the plain-Python references."""
    before = os.environ.get("LBCB_OM_PURE_PYTHON")
    os.environ["LBCB_OM_PURE_PYTHON"] = "1"
    try:
        yield
    finally:
        if before is None:
            del os.environ["LBCB_OM_PURE_PYTHON"]
        else:
            os.environ["LBCB_OM_PURE_PYTHON"] = before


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

    def warm_calls(kin=kin):
        kin.forward(path[0], guess=np.zeros(6))
        for strokes in path:
            kin.forward(strokes)

    fk_us = _best_of(repeats, warm_calls) / calls * 1e6
    with _references():
        reference = Kinematics(preset("fifth-scale-left"))
    reference_us = _best_of(repeats, lambda: warm_calls(reference)) / calls * 1e6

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
    return {"kernels": _kernels(), "fk_us_per_call": round(fk_us, 2),
            "fk_reference_us_per_call": round(reference_us, 2), "fsolve_us_per_call": round(fsolve_us, 1),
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
    return {"kernels": _kernels(), "ticks_per_s": round(best), "ticks": total,
            "real_time_factor_at_1khz": round(best / 1000.0, 1)}


def specimens(calls: int = 20_000, repeats: int = 5) -> dict:
    """``respond()`` of the nonlinear specimens along a 1 kHz biaxial path with twist
    (6 mm / 2 mm at 0.5 Hz, 0.03 rad at 0.3 Hz): µs per call, best of ``repeats``
    passes (budget 10 µs, DESIGN §10)."""
    t = np.arange(calls) * 1e-3
    path = np.zeros((calls, 6))
    path[:, 0] = 6e-3 * np.sin(2 * np.pi * 0.5 * t)
    path[:, 1] = 2e-3 * np.cos(2 * np.pi * 0.5 * t)
    path[:, 2] = 2e-5
    path[:, 5] = 0.03 * np.sin(2 * np.pi * 0.3 * t)
    rows = list(path)
    figures = {}
    for kind in ("rc-pier", "bolted-angle-column"):
        specimen = make_specimen(kind)

        def drive(specimen=specimen):
            for u in rows:
                specimen.respond(u)

        figures[f"{kind.replace('-', '_')}_respond_us"] = round(_best_of(repeats, drive) / calls * 1e6, 2)
    return {**figures, "calls": calls}


#: The mixed-mode benchmark's targets (report Fig. 5.13 with the protocol's tolerances):
#: iterative ramps per step, mean and max, on every run of one commit.
MIXED_MODE_TARGETS = {"mean_iterations": 1.3, "max_iterations": 3}


def mixed_mode(scenario_name: str = "rc-pier-lateral-axial", seed: int = 0, steps: int | None = None) -> dict:
    """The RC pier protocol of Fig. 5.13: load iterations (iterative ramps) per step and the
    worst |load error| / tolerance over the steps (≤ 1 when every step converged), over the
    first ``steps`` steps (None: all).

    Every figure but ``wall_s`` is of the virtual clock and the sensor noise of ``seed``: the
    same on every run of one commit, compiled kernels or references alike (nothing in the
    scenario reads the wall clock, a thread or an unseeded generator).
    ``wall_s`` is the run's wall-clock time, for information only."""
    chosen = scenario(scenario_name)
    start = time.perf_counter()
    results = list(itertools.islice(iter_scenario(scenario_name, seed), steps))
    elapsed = time.perf_counter() - start
    iterations = [s.iterations for s in results]
    tolerance = np.array(chosen.mixed.load_tolerance)
    ratio = max(float(np.max(np.abs(s.load_error) / tolerance)) for s in results)
    mean, most = round(float(np.mean(iterations)), 2), max(iterations)
    return {"scenario": scenario_name, "seed": seed, "kernels": _kernels(),
            "mean_iterations": mean, "max_iterations": most, "max_load_error_ratio": round(ratio, 3),
            "steps": len(results), "ramps": sum(len(s.ramps) for s in results),
            "target_mean_iterations": MIXED_MODE_TARGETS["mean_iterations"],
            "target_max_iterations": MIXED_MODE_TARGETS["max_iterations"],
            "meets_targets": bool(mean <= MIXED_MODE_TARGETS["mean_iterations"]
                                  and most <= MIXED_MODE_TARGETS["max_iterations"]),
            "wall_s": round(elapsed, 1)}


def _floor(seconds: float, rate_hz: float = 1000.0) -> TimingStats:
    """An empty loop with the worker's wait strategy: what the machine allows."""
    clock, stats = RealtimeClock(rate_hz), TimingStats(history=int(seconds * rate_hz) + 10)
    end = clock.now_s() + seconds
    while True:
        tick_s, period_s, lateness_s, overrun = clock.wait()
        stats.record(period_s, 0.0, lateness_s, clock.period_s, overrun)
        if tick_s >= end:
            return stats


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


# The loop's figures are of a worker ticking at 1 kHz while the function generator moves the box.
# An overrun skips the ticks it lost (no catch-up burst), so a loaded worker ticks somewhat fewer
# than 1000 a second; fewer than half means it did not run for most of the window (stopped or
# starved), and its period figures describe a fraction of it.
LOOP_TICKS_FLOOR = 0.5         # ticks counted, as a fraction of 1000 per second of the window
LOOP_MOVING_PHASE = "function-generator"   # the worker's phase while the sine runs


def check_loop(ticks: int, seconds: float, phase: str, figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` unless the worker counted at least
    ``LOOP_TICKS_FLOOR`` of ``seconds``' 1 kHz ticks and was still running the sine
    (``phase``) at the window's end."""
    floor = math.ceil(LOOP_TICKS_FLOOR * seconds * 1000)
    require([f"the worker counted {ticks} ticks in the {seconds:g} s window, fewer than {floor} "
             f"({LOOP_TICKS_FLOOR:g} of 1000 a second)" if not ticks >= floor else "",
             f"its phase at the window's end was {phase!r}, not {LOOP_MOVING_PHASE!r}: the box was "
             "not moving under the function generator" if phase != LOOP_MOVING_PHASE else ""],
            "the loop's figures are not of a 1 kHz worker moving the box", figures)


def loop(seconds: float = 60.0) -> dict:
    """The worker at 1 kHz in real time against the floor of an empty loop.

    1. ``floor_*``: an empty loop with the same sleep-then-spin wait, for the
       same ``seconds``, so that late-tick counts compare directly;
    2. the worker process with the plant process, a Cartesian sine from the
       function generator for ``seconds``: period error p50/p99, late ticks
       (> 2 ms late), largest lateness, resident memory at the start and end;
    3. ``virtual_ticks_per_s``: the same loop in this process on the virtual clock
       (best of five 2 s windows);
    4. ``shm_read_us``: one snapshot read of the worker's shared memory.

    Raises :class:`BenchmarkConditionNotMet` (:func:`check_loop`) when the worker did not tick
    through the window or was not running the sine at its end.
    """
    from control_worker.worker.client import WorkerClient
    from control_worker.worker.shared_state import SharedStateReader

    floor = _floor(seconds)
    tag = uuid.uuid4().hex[:8]
    tmp = Path(tempfile.mkdtemp(prefix="lbcb-bench-"))
    config = tmp / "worker.json"
    config.write_text(json.dumps({"heartbeat_timeout_s": 0}))
    socket_path, shm, link = f"/tmp/lbcb-bench-{tag}.sock", f"lbcb-bench-{tag}", f"lbcb-bench-{tag}-plant"
    worker = subprocess.Popen([sys.executable, "-m", "control_worker", "--config", str(config),
                               "--socket", socket_path, "--shm", shm, "--plant-link", link,
                               "--journal", str(tmp / "journal"), "--clock", "realtime"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    client = None
    try:
        client = WorkerClient(socket_path, connect_timeout_s=30)
        client.call("auto_balance")
        _wait(client, lambda s: s["balanced"])
        client.call("pressure", state="low")
        client.call("pressure", state="high")
        client.call("function", shape="sine", space="cartesian", amplitude=[0.002, 0.001, 0, 0, 0, 0.005],
                    frequency_hz=0.5, cycles=max(1.0, (seconds + 5) * 0.5))
        time.sleep(1.0)
        client.call("reset_timing")
        rss_start = _rss_mb(worker.pid)
        time.sleep(seconds)
        status = client.call("status")
        timing, phase = status["timing"], status["phase"]
        rss_end = _rss_mb(worker.pid)
        with SharedStateReader.attach(shm) as reader:
            reader.snapshot()
            start = time.perf_counter()
            for _ in range(2000):
                reader.snapshot()
            shm_read_us = (time.perf_counter() - start) / 2000 * 1e6
        client.call("cancel")
        client.call("shutdown")
        worker.wait(timeout=10)
    finally:
        if client is not None:
            client.close()
        if worker.poll() is None:
            worker.kill()
        stop_plant(link)
        shutil.rmtree(tmp, ignore_errors=True)
    figures = {
        "p50_period_error_ms": round(timing["p50_period_error_s"] * 1e3, 3),
        "p99_period_error_ms": round(timing["p99_period_error_s"] * 1e3, 3),
        "max_late_ms": round(timing["max_lateness_s"] * 1e3, 2),
        "late_ticks": timing["late_ticks"], "ticks": timing["ticks"],
        "floor_p99_ms": round(floor.percentile(99, "period") * 1e3, 3),
        "floor_late_ticks": floor.late_ticks, "floor_ticks": floor.ticks,
        "floor_max_late_ms": round(floor.max_lateness_s * 1e3, 2),
        "virtual_ticks_per_s": _virtual_rate(),
        "shm_read_us": round(shm_read_us, 2),
        "rss_mb": round(rss_end, 1), "rss_growth_mb": round(rss_end - rss_start, 2),
        "ticks_floor": math.ceil(LOOP_TICKS_FLOOR * seconds * 1000), "phase": phase,
    }
    check_loop(timing["ticks"], seconds, phase, figures)
    return figures


def _wait(client, predicate, timeout_s: float = 30.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = client.call("status")
        if predicate(status):
            return status
        time.sleep(0.05)
    raise TimeoutError(f"worker did not get there: {status}")


def _virtual_rate(windows: int = 5, seconds: float = 2.0) -> int:
    """Loop ticks per wall second: the worker on the virtual clock, in-process
    plant, a Cartesian sine on all axes; the best of ``windows`` runs of
    ``seconds`` of loop time each (the one least disturbed by other load)."""
    from control_worker.worker.config import WorkerConfig
    from control_worker.worker.service import Worker

    tag = uuid.uuid4().hex[:8]
    tmp = Path(tempfile.mkdtemp(prefix="lbcb-bench-"))
    worker = Worker(WorkerConfig(heartbeat_timeout_s=0), f"/tmp/lbcb-bench-{tag}.sock",
                    f"lbcb-bench-{tag}", tmp / "journal", clock="virtual")
    try:
        runner = worker.runner
        runner.auto_balance()
        runner.set_pressure("low")
        runner.set_pressure("high")
        worker._function({"shape": "sine", "space": "cartesian", "amplitude": [0.002, 0.001, 0, 0, 0, 0.005],
                          "frequency_hz": 0.5, "cycles": windows * seconds})
        best = 0.0
        for _ in range(windows):
            start_ticks, start = worker.timing.ticks, time.perf_counter()
            worker.run(seconds=runner.time_s + seconds)
            best = max(best, (worker.timing.ticks - start_ticks) / (time.perf_counter() - start))
        return round(best)
    finally:
        worker.close()
        shutil.rmtree(tmp, ignore_errors=True)


BENCHMARKS = {"kinematics": kinematics, "sim": sim, "mixed_mode": mixed_mode, "specimens": specimens,
              "loop": loop}
