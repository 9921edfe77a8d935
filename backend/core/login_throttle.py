"""Back-off on failed logins, per username and per client address, in memory.

After ``free_failures`` failures in a row, each further failure blocks the key
for ``base_delay_s · 2**(failures − free_failures)`` seconds, at most
``max_delay_s``; an attempt while blocked is refused at once (HTTP 429 with
``Retry-After``) without any password hash or database work, so a flood of
guesses costs the server almost nothing. A success clears the username's
record; an address's record is forgotten ``forget_after_s`` after its last
failure. The table is bounded: beyond ``max_entries`` keys the least recently
touched one is dropped (an attacker's own keys stay the most recent).

Addresses get a more generous allowance than usernames: one lab PC (or a proxy)
may carry several people's logins.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class _Record:
    failures: int = 0
    blocked_until: float = 0.0     # monotonic s
    last_failure: float = 0.0      # monotonic s


@dataclass(frozen=True)
class BackOff:
    """The back-off of one kind of key."""

    free_failures: int
    base_delay_s: float = 1.0
    max_delay_s: float = 300.0

    def delay_s(self, failures: int) -> float:
        """Seconds blocked after ``failures`` failures in a row (0 within the allowance)."""
        if failures < self.free_failures:
            return 0.0
        return min(self.max_delay_s, self.base_delay_s * 2.0 ** (failures - self.free_failures))


USER_BACK_OFF = BackOff(free_failures=5)
ADDRESS_BACK_OFF = BackOff(free_failures=20)


class LoginThrottle:
    """Failed-login records keyed by username and by address (thread-safe).

    Parameters
    ----------
    max_entries : int
        How many keys are remembered at most.
    forget_after_s : float
        A key with no failure for this long starts afresh.
    clock : callable
        Monotonic seconds (tests pass a fake clock).
    """

    def __init__(self, user_back_off: BackOff = USER_BACK_OFF, address_back_off: BackOff = ADDRESS_BACK_OFF,
                 max_entries: int = 10_000, forget_after_s: float = 3600.0,
                 clock: Callable[[], float] = time.monotonic):
        if max_entries < 1:
            raise ValueError("max_entries must be at least 1")
        self.back_off = {"user": user_back_off, "address": address_back_off}
        self.max_entries = max_entries
        self.forget_after_s = forget_after_s
        self.clock = clock
        self._records: OrderedDict[tuple[str, str], _Record] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _keys(username: str, address: str | None) -> list[tuple[str, str]]:
        # A digest, so that a long username costs 64 bytes of memory, not its length.
        keys = [("user", hashlib.sha256(username.encode("utf-8", "surrogatepass")).hexdigest())]
        if address:
            keys.append(("address", address[:64]))
        return keys

    def _record(self, key: tuple[str, str], now: float, create: bool) -> _Record | None:
        record = self._records.get(key)
        if record is not None and now - record.last_failure > self.forget_after_s:
            del self._records[key]
            record = None
        if record is None and create:
            record = self._records[key] = _Record()
            while len(self._records) > self.max_entries:
                self._records.popitem(last=False)
        if record is not None:
            self._records.move_to_end(key)
        return record

    def retry_after_s(self, username: str, address: str | None) -> float:
        """Seconds until a login as ``username`` from ``address`` may be tried (0: now)."""
        now = self.clock()
        with self._lock:
            waits = [record.blocked_until - now for key in self._keys(username, address)
                     if (record := self._record(key, now, create=False)) is not None]
        return max([0.0, *waits])

    def failed(self, username: str, address: str | None) -> None:
        """Count a failed login against both keys."""
        now = self.clock()
        with self._lock:
            for key in self._keys(username, address):
                record = self._record(key, now, create=True)
                record.failures += 1
                record.last_failure = now
                record.blocked_until = now + self.back_off[key[0]].delay_s(record.failures)

    def succeeded(self, username: str) -> None:
        """A correct password: the username starts afresh."""
        with self._lock:
            self._records.pop(self._keys(username, None)[0], None)

    def __len__(self) -> int:
        return len(self._records)


def retry_after_header(seconds: float) -> str:
    """``Retry-After`` in whole seconds, rounded up (at least 1)."""
    return str(max(1, math.ceil(seconds)))
