"""Ramp-hold with the digital integrator, in actuator space (report §5.2.2).

One :class:`RampHoldStep` per target. Every tick it is given the time and the
measured strokes and returns the six stroke commands:

- ramp (fixed time T^R): half-sine from the last target to the new one, plus
  the integrator constant carried from the last step, Eqs. (5.1)-(5.2);
- convergence (open-ended): while any |δl^t − δl^m| > δl_tol (Eq. 5.3), the
  integrator constant grows by G_I·(δl^t − δl^m)·Δt (Eq. 5.4) and the command
  is δl^t + δl^i (Eq. 5.5). δl^m is the mean of the last ``settle_window``
  readings, and the pistons must also have settled: the means of the window's
  two halves may differ by at most ``SETTLED_FRACTION``·δl_tol. A piston still
  moving through the target passes the mean test for a moment while the
  integrator holds the lag it collected during the ramp; declared converged
  then, it goes on past the target and holds there (a 3 mm step with a 0.1 s
  ramp held 1.5 tolerances off);
- hold (T^H): the command stays at the converged value (Eq. 5.6) while the
  strokes and forces are averaged.

Anti-windup: the correction a step adds to δl^i is clamped to
``integrator_limit_m`` per actuator, and δl^i holds its value in any tick in
which a valve is saturated (|command − stroke| > ``saturation_error_m``) or an
actuator is near its force capacity (|f| ≥ ``force_fraction``·capacity):
then more command would not move the piston, only wind the integrator up.

With ``integrator=False`` the convergence phase is skipped: the proportional
loop alone, as in the report's Fig. 5.3.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from enum import Enum

from pydantic import BaseModel, ConfigDict, Field, field_validator

from control_worker.control.faults import StepFault

Six = tuple[float, float, float, float, float, float]

# Report §5.2.3: 0.02 mm for X1, X2 (102 mm stroke), 0.01 mm for the others.
DEFAULT_TOLERANCE_M: Six = (2e-5, 2e-5, 1e-5, 1e-5, 1e-5, 1e-5)

#: Largest difference between the means of the tolerance window's two halves, as a
#: fraction of the tolerance, for the strokes to count as settled (0.25 of 20 µm over
#: 10 ticks of 1 ms: 0.5 mm/s). At 0.5 a 3 mm step with a 0.1 s ramp still held
#: 1.4 tolerances off; at 0.25 every step measured held within 0.91 of its tolerance.
#: Noise must not keep a settled piston converging: for Z's 10 µm the bound, 2.5 µm, is
#: 3.7 standard deviations of the half-means' difference with the simulated LVDTs'
#: 1.5 µm noise (at 0.1 it is 1.5 and most ticks would fail on noise alone).
SETTLED_FRACTION = 0.25


class RampHoldSettings(BaseModel):
    """Timing, gains and tolerances of the ramp-hold procedure."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    ramp_time_s: float = Field(3.0, gt=0, description="T^R")
    hold_time_s: float = Field(3.0, ge=0, description="T^H")
    integrator: bool = True
    integrator_gain_per_s: float = Field(3.0, gt=0, le=50, description="G_I")
    tolerance_m: Six = DEFAULT_TOLERANCE_M
    convergence_timeout_s: float = Field(30.0, gt=0)
    settle_window: int = Field(20, ge=1, le=1000,
                               description="ticks averaged for the tolerance test (noise)")
    integrator_limit_m: float = Field(
        2e-3, gt=0, le=0.01,
        description="largest |δl^i − δl^i at the step's start| per actuator, m (Eq. 5.4 clamped)")
    saturation_error_m: float = Field(
        1e-3, gt=0, description="|command − stroke| beyond which a valve is taken as saturated, m")
    force_fraction: float = Field(
        0.95, gt=0, le=1,
        description="|force| / rated capacity at which the integrator stops (the RC pier's "
                    "3 mm orbit converges with Z2 at 0.91)")

    def check_within(self, bounds: RampHoldSettings) -> None:
        """Refuse per-step settings looser than ``bounds`` (the configuration in force)
        where looser is less safe: a valve taken as saturated later, more integrator
        authority, a longer wait before a timeout holds, the integrator running closer
        to the actuators' capacity.

        Raises
        ------
        ValueError
            Naming each setting and the configuration's bound.
        """
        looser = [f"{name} {getattr(self, name):g} > {getattr(bounds, name):g}"
                  for name in ("saturation_error_m", "integrator_limit_m", "convergence_timeout_s",
                               "force_fraction")
                  if getattr(self, name) > getattr(bounds, name)]
        if looser:
            raise ValueError("step settings beyond the configuration's ramp_hold: " + "; ".join(looser)
                             + " (an admin widens the configuration)")

    @field_validator("tolerance_m")
    @classmethod
    def _positive(cls, value: Six) -> Six:
        if any(v <= 0 for v in value):
            raise ValueError("stroke tolerances must be positive")
        return value


class Phase(str, Enum):
    RAMP = "ramp"
    CONVERGE = "converge"
    HOLD = "hold"
    DONE = "done"
    FAILED = "failed"


class ConvergenceTimeout(StepFault):
    """The strokes did not reach tolerance in time; the command was held."""


class RampHoldStep:
    """One ramp-hold step in actuator space.

    Parameters
    ----------
    previous_target, target : sequence of 6 floats
        δl^t_{N−1} and δl^t_N, m.
    integrator_constant : sequence of 6 floats
        δl^i at the end of the last step, m.
    settings : RampHoldSettings
    start_time_s : float
        t^R_N, the start of the ramp.
    force_capacity_n : sequence of 6 floats, optional
        Rated force of each actuator, N; without it the force test of the
        anti-windup is off.

    Notes
    -----
    The clamp bounds the correction this step adds, |δl^i − δl^i_start|,
    not |δl^i| itself: δl^i also carries the balance offset and the
    compensation of the load already on the specimen (the P loop's
    force-dependent residual, ~0.1 mm per kN, 0.46 mm in the RC pier's
    lateral-axial scenario), so a bound on |δl^i| would have to be as wide
    as the largest load. What one step may add is set by its own change of
    load: 0.5 mm in Z1 for a 2 mm step on the aluminium column from rest,
    1.0 mm from −2 mm to +2 mm, ~1.25 mm for a swing across a fifth-scale
    actuator's ±4.4 kN, hence the 2 mm default: a hundred Z tolerances, not
    a few, because the residual it removes is the load's, not the noise's.
    The valve-saturation and force tests stop windup long before it.
    """

    def __init__(self, previous_target, target, integrator_constant,
                 settings: RampHoldSettings, start_time_s: float, force_capacity_n=None):
        self.settings = settings
        self.previous_target = [float(v) for v in previous_target]
        self.target = [float(v) for v in target]
        self.integrator = [float(v) for v in integrator_constant]
        limit = settings.integrator_limit_m
        self._integrator_bounds = [(i - limit, i + limit) for i in self.integrator]
        self._force_bounds = (None if force_capacity_n is None else
                              [settings.force_fraction * float(f) for f in force_capacity_n])
        self.windup_ticks = 0
        self.ramp_fraction = 0.0
        self.start_time_s = start_time_s
        self.phase = Phase.RAMP
        self.iterations = 0
        self.converged = False
        self.convergence_time_s = 0.0
        self._half_span = [(n - p) / 2.0 for n, p in zip(self.target, self.previous_target)]
        self._middle = [(n + p) / 2.0 for n, p in zip(self.target, self.previous_target)]
        self._window: deque[list[float]] = deque()
        self._window_sum = [0.0] * 6
        self._phase_start = self._last_time = start_time_s
        self._hold_count = 0
        self._stroke_sum = [0.0] * 6
        self._force_sum = [0.0] * 6
        self.command = [p + i for p, i in zip(self.previous_target, self.integrator)]

    @property
    def done(self) -> bool:
        return self.phase is Phase.DONE

    def update(self, time_s: float, strokes, forces) -> list[float]:
        """Advance to ``time_s`` with measured strokes (m) and forces (N); return commands (m)."""
        s = self.settings
        if self.phase is Phase.RAMP:
            elapsed = time_s - self.start_time_s
            if elapsed < s.ramp_time_s:
                shape = math.sin(math.pi * (elapsed / s.ramp_time_s - 0.5))            # Eq. (5.1)
                self.ramp_fraction = 0.5 * (shape + 1.0)
                self.command = [h * shape + m + i for h, m, i in
                                zip(self._half_span, self._middle, self.integrator)]
                return self.command
            self.ramp_fraction = 1.0
            self.command = [t + i for t, i in zip(self.target, self.integrator)]
            self._enter(Phase.CONVERGE if s.integrator else Phase.HOLD, time_s)
        if self.phase is Phase.CONVERGE:
            self._push(strokes)
            if len(self._window) == s.settle_window and self._within_tolerance():
                self.convergence_time_s = time_s - self._phase_start
                self.converged = True
                self._enter(Phase.HOLD, time_s)
            elif time_s - self._phase_start > s.convergence_timeout_s:
                self.phase = Phase.FAILED
                worst = self._worst_error()
                raise ConvergenceTimeout(
                    f"strokes not within tolerance after {s.convergence_timeout_s:g} s "
                    f"(worst error {worst * 1e3:.4f} mm); holding at the measured strokes")
            else:
                gain_dt = s.integrator_gain_per_s * (time_s - self._last_time)             # Eq. (5.4)
                self._last_time = time_s
                if self._may_integrate(strokes, forces):
                    self.integrator = [min(hi, max(lo, i + gain_dt * (t - m))) for i, t, m, (lo, hi) in
                                       zip(self.integrator, self.target, strokes, self._integrator_bounds)]
                    self.iterations += 1
                else:
                    self.windup_ticks += 1
                self.command = [t + i for t, i in zip(self.target, self.integrator)]        # Eq. (5.5)
                return self.command
        if self.phase is Phase.HOLD:                                                        # Eq. (5.6)
            self._hold_count += 1
            self._stroke_sum = [a + b for a, b in zip(self._stroke_sum, strokes)]
            self._force_sum = [a + b for a, b in zip(self._force_sum, forces)]
            if time_s - self._phase_start >= s.hold_time_s:
                self.phase = Phase.DONE
        return self.command

    def _may_integrate(self, strokes, forces) -> bool:
        """False while a valve is saturated or an actuator is near its capacity (anti-windup)."""
        saturation = self.settings.saturation_error_m
        if not all(abs(c - m) <= saturation for c, m in zip(self.command, strokes)):
            return False
        return self._force_bounds is None or all(abs(f) < b for f, b in zip(forces, self._force_bounds))

    def _enter(self, phase: Phase, time_s: float) -> None:
        self.phase = phase
        self._phase_start = self._last_time = time_s    # Δt of Eq. (5.4) counts from here
        self._window.clear()
        self._window_sum = [0.0] * 6

    def _push(self, strokes) -> None:
        """Moving window of the last ``settle_window`` readings, kept as a running sum."""
        sample = list(strokes)
        self._window.append(sample)
        total = list(map(operator.add, self._window_sum, sample))
        if len(self._window) > self.settings.settle_window:
            total = list(map(operator.sub, total, self._window.popleft()))
        self._window_sum = total

    def _mean_strokes(self) -> list[float]:
        scale = 1.0 / len(self._window)
        return [v * scale for v in self._window_sum]

    def _within_tolerance(self) -> bool:                                                  # Eq. (5.3)
        tolerance = self.settings.tolerance_m
        if not all(abs(t - m) <= tol for t, m, tol in zip(self.target, self._mean_strokes(), tolerance)):
            return False
        return self._settled(tolerance)

    def _settled(self, tolerance) -> bool:
        """Whether the means of the window's older and newer halves agree within
        ``SETTLED_FRACTION`` of the tolerance (a window of one reading: settled)."""
        half = len(self._window) // 2
        if half == 0:
            return True
        older = [sum(column) / half for column in zip(*list(self._window)[:half])]
        newer = [sum(column) / half for column in zip(*list(self._window)[-half:])]
        return all(abs(n - o) <= SETTLED_FRACTION * tol for n, o, tol in zip(newer, older, tolerance))

    def _worst_error(self) -> float:
        if not self._window:
            return math.nan
        return max(abs(t - m) for t, m in zip(self.target, self._mean_strokes()))

    def hold_means(self) -> tuple[list[float], list[float]]:
        """Strokes (m) and forces (N) averaged over the hold phase."""
        n = max(self._hold_count, 1)
        return [v / n for v in self._stroke_sum], [v / n for v in self._force_sum]
