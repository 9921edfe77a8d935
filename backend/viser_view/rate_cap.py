"""A token bucket: at most ``rate`` units a second on average, ``burst`` at once.

The ``/viser`` relay (:mod:`backend.viser_view.routes`) keeps three per socket:
browser messages a second (over the cap: dropped), refused browser messages (over
the cap: the socket is closed) and viser's bytes to the browser (over the cap: the
relay waits, so viser's own buffer holds and coalesces the scene updates).
"""

from __future__ import annotations

import time


class TokenBucket:
    """``burst`` tokens, refilled at ``rate`` a second.

    Parameters
    ----------
    rate : float
        Tokens added per second (> 0).
    burst : float
        The most tokens held (> 0); the bucket starts full.
    """

    def __init__(self, rate: float, burst: float, clock=time.monotonic):
        if not (rate > 0 and burst > 0):
            raise ValueError("a token bucket's rate and burst must be positive")
        self.rate, self.burst, self._clock = float(rate), float(burst), clock
        self._tokens, self._at = self.burst, clock()

    def _refill(self) -> None:
        now = self._clock()
        self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
        self._at = now

    def take(self, amount: float = 1.0) -> bool:
        """Take ``amount`` tokens if there are that many; False (none taken) otherwise."""
        self._refill()
        if self._tokens < amount:
            return False
        self._tokens -= amount
        return True

    def wait_for(self, amount: float) -> float:
        """Take ``amount`` tokens (at most ``burst``) now, going into debt; the seconds
        to wait until the debt is paid off (0 when there was enough)."""
        self._refill()
        self._tokens -= min(amount, self.burst)
        return max(0.0, -self._tokens / self.rate)
