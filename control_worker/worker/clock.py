"""Loop clocks and per-tick timing (DESIGN §10).

``RealtimeClock`` waits for a fixed period on ``time.perf_counter_ns``: it
sleeps until ~0.3 ms before the deadline (Linux timer slack is ~50 µs, and
``time.sleep`` wakes late under load), then spins. A tick that starts more
than a period late skips the ticks it missed instead of firing a burst of
catch-up ticks (the schedule stays on its grid, origin + k·period); it is
counted as an overrun. ``VirtualClock`` never waits: the
simulated plant advances by one period per tick, as fast as the CPU allows.
"""

from __future__ import annotations

import time

import numpy as np

LATE_S = 2e-3          # a tick this late is a "late tick" (the required threshold)
_SPIN_S = 3e-4


class TimingStats:
    """Period, compute time and lateness of every tick, with a history for percentiles.

    Parameters
    ----------
    history : int
        Lateness values kept (preallocated ring) for :meth:`percentile`.
    """

    def __init__(self, history: int = 120_000):
        self.period_s = self.compute_s = self.lateness_s = self.max_lateness_s = 0.0
        self.ticks = self.overruns = self.late_ticks = 0
        # Written now (np.zeros would leave the pages untouched until the first
        # pass): no page faults in the loop, flat resident memory.
        self._lateness = np.full(history, 0.0)
        self._period_error = np.full(history, 0.0)

    def record(self, period_s: float, compute_s: float, lateness_s: float, nominal_s: float,
               overrun: bool) -> None:
        self.period_s, self.compute_s, self.lateness_s = period_s, compute_s, lateness_s
        self.max_lateness_s = max(self.max_lateness_s, lateness_s)
        slot = self.ticks % len(self._lateness)
        self._lateness[slot] = lateness_s
        self._period_error[slot] = abs(period_s - nominal_s)
        self.ticks += 1
        self.overruns += overrun
        self.late_ticks += lateness_s > LATE_S

    def percentile(self, q: float, what: str = "lateness") -> float:
        """q-th percentile (0-100) of the recorded lateness or period error, s."""
        values = self._lateness if what == "lateness" else self._period_error
        n = min(self.ticks, len(values))
        return float(np.percentile(values[:n], q)) if n else 0.0


class RealtimeClock:
    """Fixed-rate ticks on the monotonic clock.

    ``origin_ns``: a ``perf_counter_ns`` instant to tick in step with (a
    station's epoch: every process of the station that anchors its clock
    there ticks at ``origin + k·period``, its time the station's time); by
    default the clock starts now.
    """

    def __init__(self, rate_hz: float, origin_ns: int | None = None):
        if not 1 <= rate_hz <= 10_000:
            raise ValueError("rate must be between 1 and 10000 Hz")
        self.period_s = 1.0 / rate_hz
        self._period_ns = int(round(1e9 / rate_hz))
        now = time.perf_counter_ns()
        self._origin_ns = now if origin_ns is None else int(origin_ns)
        if self._origin_ns > now:
            raise ValueError("a clock's origin is not in the future")
        # The first tick is the schedule's next one at or after now: k·period from the origin.
        self._next_ns = self._origin_ns + (now - self._origin_ns) // self._period_ns * self._period_ns
        self._last_ns = now

    def tick_at(self, instant_ns: int) -> int:
        """The index of the tick scheduled at or just before ``instant_ns`` (from the origin)."""
        return (instant_ns - self._origin_ns) // self._period_ns

    def now_s(self) -> float:
        return (time.perf_counter_ns() - self._origin_ns) * 1e-9

    def wait(self) -> tuple[float, float, float, bool]:
        """Wait for the next tick: (tick time s, actual period s, lateness s, overrun)."""
        self._next_ns += self._period_ns
        target = self._next_ns
        remaining = (target - time.perf_counter_ns()) * 1e-9
        if remaining > _SPIN_S:
            time.sleep(remaining - _SPIN_S)
        now = time.perf_counter_ns()
        while now < target:
            now = time.perf_counter_ns()
        lateness_ns = now - target
        overrun = lateness_ns > self._period_ns
        if overrun:
            # Re-anchor on the schedule's grid (the tick at or just before now), not on now: no
            # burst of catch-up ticks, and the next tick is still origin + k·period (a
            # station's boxes stay on the station's ticks after one of them was late).
            self._next_ns = self._origin_ns + (now - self._origin_ns) // self._period_ns * self._period_ns
        period_s = (now - self._last_ns) * 1e-9
        self._last_ns = now
        return (now - self._origin_ns) * 1e-9, period_s, lateness_ns * 1e-9, overrun


class VirtualClock:
    """Ticks as fast as the CPU allows; time advances one period per tick."""

    def __init__(self, rate_hz: float):
        if not 1 <= rate_hz <= 10_000:
            raise ValueError("rate must be between 1 and 10000 Hz")
        self.period_s = 1.0 / rate_hz
        self._time_s = 0.0

    def now_s(self) -> float:
        return self._time_s

    def wait(self) -> tuple[float, float, float, bool]:
        self._time_s += self.period_s
        return self._time_s, self.period_s, 0.0, False
