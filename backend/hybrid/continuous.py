"""A hybrid run as one continuous trajectory: the boxes never stop between steps.

In ramp-hold (``coordinator.HybridSimulation.step``) every step ramps, converges,
holds and averages at each box. In a continuous run (the model file's
``continuous`` section) every experimental site runs a continuous test
(``control_worker/control/continuous.py``): the alpha-OS predictor x̃_{n+1}
(Eq. 2.9) of each step is posted to every box as its next target, the boxes
move through the targets at one every Δt × time scale, and when they reach it
the loads measured at that instant come back; the corrector (Eqs. 2.12-2.15)
commits the step with them (Eq. 2.11 as in ramp-hold) and the next predictor is
posted at once, so the box heads for it without stopping. Load-controlled DOFs
(a pier's axial force) follow the continuous load loop; the coordinator never
waits for them to converge. Before the motion starts, a box with held loads takes
one mixed-mode ramp-hold step where it stands, so the gravity load is on (as a lab
applies it before the earthquake).

All sites tick together, one tick of every box per tick of the run's clock:
``virtual`` (as fast as the machine allows) or ``realtime`` (paced to the wall
clock, :class:`WallClockPacer`: a time scale of 10 takes ten times the record's
duration). Only in-process simulated sites can run continuously: a
remote gateway and the backend's own worker take ramp-hold steps, and a model
that puts one in a continuous run is refused before anything moves.

The error indicators (:class:`ErrorIndicators`), recorded with every step:

- ``tracking_error_m`` (``_rad``): the largest |u^m − u^t| at the instant a
  target was reached, over the boxes' displacement-controlled translations
  (rotations);
- ``load_error_ratio``: the largest |F^m − F^held| / |F^held| on a held DOF;
- ``energy_error_ratio``: Mosqueda's energy error, the energy the tracking errors
  added to the structure, over the largest input energy so far,
  Σ ½(f_k + f_{k−1})·Δx̃ (f the earthquake's effective force, x̃ the displacements
  imposed). The energy error is the work the model was told the specimen did
  less the work it did: Σ F̄·Δu^t − Σ F̄^m·Δu^m over every box's displacement DOFs
  (scaled to the model by s_f/s_d), F the loads the integrator was given (Eq. 2.11)
  and F^m the measured ones. Given F^m itself it is Mosqueda's Σ F̄^m·(Δu^t − Δu^m);
  Eq. 2.11 takes the elastic part of a lag out of it, so what is left is what the
  correction does not reach (a lag on a damper's or a yielding pier's force). It is
  given (and its bound checked) from ``bounds.check_after_s`` of model time on: before,
  the input energy is near zero and any ratio is noise.

A run whose indicator passes its bound (``continuous.bounds``) stops before the
step is committed, every box holding (``IndicatorBoundExceeded``, a site failure:
a backend run halts, resumable).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from backend.hybrid.coordinator import HybridSimulation, StepRecord
from backend.hybrid.experimental import ExperimentalSubstructure
from backend.hybrid.model_file import ContinuousModel, ErrorBounds
from backend.hybrid.numerical import HybridStepFailed, SiteStepFailed
from control_worker.control.continuous import Sample

#: The held loads are put on within this fraction of their targets before a continuous run moves.
PRELOAD_TOLERANCE = 0.002

__all__ = ["ContinuousRun", "ContinuousSummary", "ErrorIndicators", "IndicatorBoundExceeded"]


class WallClockPacer:
    """Ticks paced to the wall clock: tick k is due ``k·period_s`` after the first. A tick that
    comes late is not skipped: the ticks after it run at once until the schedule is caught up
    (the boxes are simulated in this loop, so a burst of ticks is what the same motion would
    have done on time, and the test's time stays the wall's; the worker's ``RealtimeClock``
    skips instead, because its plant does not wait)."""

    def __init__(self, period_s: float):
        self.period_s = period_s
        self._start = time.perf_counter()
        self._ticks = 0

    def wait(self) -> bool:
        """Until the next tick is due; True if it was already more than a period late."""
        self._ticks += 1
        remaining = self._start + self._ticks * self.period_s - time.perf_counter()
        if remaining > 0:
            time.sleep(remaining)
        return remaining < -self.period_s


class IndicatorBoundExceeded(SiteStepFailed):
    """An error indicator passed its bound: the step is not committed and every box holds."""


@dataclass
class ContinuousSummary:
    """What a continuous run measured (SI units).

    Attributes
    ----------
    steps : int
        Steps committed by this run.
    test_time_s, wall_s : float
        The boxes' clock over the trajectory, and the wall time it took (from the first
        target; the held loads are put on before).
    tracking_errors_m : list of float
        Each step's ``tracking_error_m``.
    max_load_error_ratio, energy_error_ratio : float
        The largest load error ratio; the last energy error ratio.
    delay_s, compensated_delay_s : dict
        Per substructure: the box's delay measured at the end, and the lead compensating it.
    late_ticks : int
        Ticks the boxes' paths ran slowed waiting for a target.
    overruns : int
        Ticks of a realtime clock that came late (0 on the virtual clock).
    """

    steps: int = 0
    test_time_s: float = 0.0
    wall_s: float = 0.0
    tracking_errors_m: list[float] = field(default_factory=list)
    max_load_error_ratio: float = 0.0
    energy_error_ratio: float = 0.0
    delay_s: dict = field(default_factory=dict)
    compensated_delay_s: dict = field(default_factory=dict)
    late_ticks: int = 0
    overruns: int = 0

    def tracking_error_p95_m(self) -> float:
        """The 95th percentile of the steps' tracking errors, m (0 with no step)."""
        return float(np.percentile(self.tracking_errors_m, 95)) if self.tracking_errors_m else 0.0

    def to_dict(self) -> dict:
        """JSON-safe, with ``tracking_error_p95_m`` and without the per-step list."""
        return {"steps": self.steps, "test_time_s": self.test_time_s, "wall_s": self.wall_s,
                "tracking_error_p95_m": self.tracking_error_p95_m(),
                "max_tracking_error_m": max(self.tracking_errors_m, default=0.0),
                "max_load_error_ratio": self.max_load_error_ratio, "energy_error_ratio": self.energy_error_ratio,
                "delay_s": dict(self.delay_s), "compensated_delay_s": dict(self.compensated_delay_s),
                "late_ticks": self.late_ticks, "overruns": self.overruns}


class ErrorIndicators:
    """The error indicators of a continuous run, step by step (module docstring).

    Parameters
    ----------
    simulation : HybridSimulation
        For the earthquake's effective force and Δt.
    experimental : list of ExperimentalSubstructure
        The boxes, in the order their samples are given.
    bounds : ErrorBounds
    """

    def __init__(self, simulation: HybridSimulation, experimental: list[ExperimentalSubstructure],
                 bounds: ErrorBounds):
        self.simulation, self.experimental, self.bounds = simulation, experimental, bounds
        self._last: list[Sample | None] = [None] * len(experimental)
        self._x = np.array(simulation.integrator.displacement, dtype=float)
        self.input_energy_j = 0.0
        self.peak_input_energy_j = 0.0
        self.energy_error_j = 0.0

    def evaluate(self, index: int, samples: list[Sample], displacement: np.ndarray) -> dict:
        """The indicators of step ``index`` (its samples, and the structure's displacement x̃
        imposed), without taking them in; :meth:`accept` does once the step is committed."""
        tracking_m = tracking_rad = load_ratio = 0.0
        energy_error = self.energy_error_j
        for sub, sample, last in zip(self.experimental, samples, self._last):
            held = sub.mapping.held_loads
            moved = [i for i in range(6) if i not in held]
            error = sample.measured - sample.target
            tracking_m = max([tracking_m] + [abs(error[i]) for i in moved if i < 3])
            tracking_rad = max([tracking_rad] + [abs(error[i]) for i in moved if i >= 3])
            for dof, load in held.items():
                load_ratio = max(load_ratio, abs(sample.loads[dof] - load) / max(abs(load), 1.0))
            if last is not None and moved:
                used = 0.5 * (sub.corrected_loads(sample.target, sample.measured, sample.loads)
                              + sub.corrected_loads(last.target, last.measured, last.loads))[moved]
                taken = 0.5 * (sample.loads + last.loads)[moved]
                told = float(used @ (sample.target - last.target)[moved])        # the model's work
                done = float(taken @ (sample.measured - last.measured)[moved])   # the specimen's
                energy_error += sub.mapping.force_scale / sub.mapping.displacement_scale * (told - done)
        ground = self.simulation.ground
        f0, f1 = ground.force(index - 1), ground.force(index)
        input_energy = self.input_energy_j + float(0.5 * (f0 + f1) @ (displacement - self._x))
        peak = max(self.peak_input_energy_j, abs(input_energy))
        # before check_after_s the input energy is near zero and any ratio noise: none is given
        meaningful = index * self.simulation.dt_s >= self.bounds.check_after_s and peak > 0
        return {"tracking_error_m": tracking_m, "tracking_error_rad": tracking_rad, "load_error_ratio": load_ratio,
                "energy_error_j": energy_error, "input_energy_j": input_energy,
                "energy_error_ratio": abs(energy_error) / peak if meaningful else None}

    def exceeded(self, index: int, indicators: dict) -> str | None:
        """Why step ``index``'s indicators stop the run (a bound passed), or None."""
        b = self.bounds
        if b.tracking_error_m is not None and indicators["tracking_error_m"] > b.tracking_error_m:
            return (f"the tracking error {indicators['tracking_error_m'] * 1e3:.4g} mm passed its bound "
                    f"{b.tracking_error_m * 1e3:.4g} mm")
        if b.load_error_ratio is not None and indicators["load_error_ratio"] > b.load_error_ratio:
            return (f"the held load's error {indicators['load_error_ratio']:.3%} passed its bound "
                    f"{b.load_error_ratio:.3%}")
        ratio = indicators["energy_error_ratio"]
        if b.energy_error_ratio is not None and ratio is not None and ratio > b.energy_error_ratio:
            return (f"the energy error {indicators['energy_error_ratio']:.3%} of the input energy passed its bound "
                    f"{b.energy_error_ratio:.3%}")
        return None

    def accept(self, samples: list[Sample], displacement: np.ndarray, indicators: dict) -> None:
        """The step is committed: its samples and energies are the next step's start."""
        self._last = list(samples)
        self._x = np.array(displacement, dtype=float)
        self.input_energy_j = indicators["input_energy_j"]
        self.peak_input_energy_j = max(self.peak_input_energy_j, abs(self.input_energy_j))
        self.energy_error_j = indicators["energy_error_j"]


class ContinuousRun:
    """A hybrid simulation stepped as one continuous trajectory of its boxes.

    Parameters
    ----------
    simulation : HybridSimulation
        Built with simulated sites for every experimental substructure.
    model : ContinuousModel
        Time scale, clock, trajectory settings, bounds.

    Raises
    ------
    ValueError
        An experimental substructure whose site cannot run continuously (not an in-process
        simulated box), or sites on different tick rates; nothing moves.
    """

    def __init__(self, simulation: HybridSimulation, model: ContinuousModel):
        self.simulation, self.model = simulation, model
        self.experimental = [sub for sub in simulation.substructures if isinstance(sub, ExperimentalSubstructure)]
        unable = [sub.name for sub in self.experimental if not hasattr(sub.site, "continuous")]
        if unable:
            raise ValueError(f"substructures {unable} cannot run continuously: only simulated sites can "
                             "(a remote gateway and the backend's own worker take ramp-hold steps); remove "
                             "the model's continuous section to run them ramp-hold")
        periods = {sub.site.runner.daq.period_s for sub in self.experimental}
        if len(periods) > 1:
            raise ValueError(f"the sites tick at different rates ({sorted(periods)} s): one clock ticks them all")
        self.period_s = periods.pop() if periods else 1e-3
        self.settings = model.settings()
        self.ticks_per_step = simulation.dt_s * self.settings.time_scale / self.period_s
        if self.ticks_per_step < 1.0:
            raise ValueError(f"Δt × time scale = {simulation.dt_s * self.settings.time_scale:g} s is shorter than "
                             f"one tick ({self.period_s:g} s)")
        self.indicators = ErrorIndicators(simulation, self.experimental, model.bounds)
        self.summary = ContinuousSummary()

    def run(self, on_step: Callable[[StepRecord], None] | None = None,
            should_stop: Callable[[], bool] | None = None) -> list[StepRecord]:
        """Step to the end (or until ``should_stop()``, asked after every step); the records.

        Raises
        ------
        HybridStepFailed
            As :meth:`HybridSimulation.step`; a box's fault or a bound passed is a
            ``SiteStepFailed``. Every box holds; the steps before are in ``self.records``.
        """
        sim = self.simulation
        self.records = []
        for sub in self.experimental:
            if sub.mapping.held_loads:        # the held loads (gravity) on before the motion starts
                self._at(sub, sim.index, lambda sub=sub: self._preload(sub))
        sessions = [sub.site.continuous(sub.mapping.modes, self.ticks_per_step, self.settings)
                    for sub in self.experimental]
        self.records: list[StepRecord] = []
        started_wall = time.perf_counter()            # the record's trajectory, from here
        started_test = self._test_time()
        clock = WallClockPacer(self.period_s) if self.model.clock == "realtime" else None
        try:
            while not sim.done:
                x_pred = sim.predict()
                targets = [np.array(sub.mapping.control_target(x_pred[sub.dof_indices])) for sub in self.experimental]
                for sub, session, target in zip(self.experimental, sessions, targets):
                    self._at(sub, sim.index + 1, lambda: session.post(target))
                r_pred = sim.linear_and_numerical_force(x_pred)
                samples = self._tick_until_reached(sessions, clock, sim.index + 1)
                record = self._commit(x_pred, r_pred, samples, sessions)
                self.records.append(record)
                if on_step is not None:
                    on_step(record)
                if should_stop is not None and should_stop():
                    break
            for sub, session in zip(self.experimental, sessions):
                self._at(sub, sim.index, session.finish)
        except BaseException:
            for session in sessions:
                session.hold()
            raise
        finally:
            self._summarise(sessions, started_wall, started_test)
        return self.records

    def _preload(self, sub: ExperimentalSubstructure) -> None:
        """The held loads on where the box stands (the target of the committed displacement),
        within :data:`PRELOAD_TOLERANCE` of their targets so the first step starts
        well inside it."""
        target = sub.mapping.control_target(self.simulation.integrator.displacement[sub.dof_indices])
        result = sub.site.preload(target, sub.mapping.modes, PRELOAD_TOLERANCE)
        if not result.converged:
            raise SiteStepFailed(f"{sub.name}: the held loads were not reached before the motion; the box holds")

    def _tick_until_reached(self, sessions, clock, index: int) -> list[Sample]:
        """Tick every box (on the clock) until each has reached step ``index``'s target."""
        samples: list[Sample | None] = [None] * len(sessions)
        while any(sample is None for sample in samples):
            if clock is not None and clock.wait():
                self.summary.overruns += 1
            for k, (sub, session) in enumerate(zip(self.experimental, sessions)):
                sample = self._at(sub, index, session.tick)
                if sample is not None:
                    samples[k] = sample
        return samples

    def _commit(self, x_pred: np.ndarray, r_pred: np.ndarray, samples: list[Sample], sessions) -> StepRecord:
        """Eq. 2.11 at every box from its sample, the indicators checked, the step committed."""
        sim = self.simulation
        index = sim.index + 1
        forces = [sub.force_at(sample.target, sample.measured, sample.loads,
                               {"time_s": sample.time_s, "late_ticks": sample.late_ticks,
                                "delay_s": session.test.delay_s,
                                "compensated_delay_s": session.test.compensated_delay_s})
                  for sub, sample, session in zip(self.experimental, samples, sessions)]
        r_pred = r_pred.copy()
        for sub, force in zip(self.experimental, forces):
            r_pred[sub.dof_indices] += force
        indicators = self.indicators.evaluate(index, samples, x_pred)
        why = self.indicators.exceeded(index, indicators)
        if why is not None:
            raise IndicatorBoundExceeded(f"step {index}: {why}; the step is not committed and every box holds")
        self.indicators.accept(samples, x_pred, indicators)
        self.summary.tracking_errors_m.append(indicators["tracking_error_m"])
        self.summary.max_load_error_ratio = max(self.summary.max_load_error_ratio, indicators["load_error_ratio"])
        if indicators["energy_error_ratio"] is not None:
            self.summary.energy_error_ratio = indicators["energy_error_ratio"]
        self.summary.late_ticks += sum(sample.late_ticks for sample in samples)
        return sim.commit(x_pred, r_pred, indicators)

    def _at(self, sub: ExperimentalSubstructure, index: int, action):
        """``action()`` at a box: its failure is the site's (the box holds), named."""
        try:
            return action()
        except HybridStepFailed:
            raise
        except Exception as error:
            raise SiteStepFailed(f"step {index}: {sub.name}: {type(error).__name__}: {error}; the box holds") \
                from error

    def _test_time(self) -> float:
        return max((sub.site.runner.time_s for sub in self.experimental), default=0.0)

    def _summarise(self, sessions, started_wall: float, started_test: float) -> None:
        s = self.summary
        s.steps = len(self.records)
        s.wall_s = time.perf_counter() - started_wall
        s.test_time_s = self._test_time() - started_test
        for sub, session in zip(self.experimental, sessions):
            s.delay_s[sub.name] = session.test.delay_s
            s.compensated_delay_s[sub.name] = session.test.compensated_delay_s
