"""Back-off on failed logins and on refused invitation links, in memory.

The policy, and why: a guesser must be slowed down, but wrong guesses must
never lock a real user out. Several people (a lab PC, or every client behind a
proxy) can share one address, so the address alone must never be a reason to
refuse somebody's right password.

- **Per (username, address)**, the guard against guessing a password: after
  ``PAIR_BACK_OFF.free_failures`` failures in a row, each further failure
  blocks that name from that address for ``base_delay_s · 2**k`` seconds, at
  most ``max_delay_s``. An attempt while blocked is refused at once (HTTP 429
  with ``Retry-After``), with no password hash and nothing written, so a flood
  of guesses costs the server almost nothing. Only the guesser's own address
  waits: the same name from another address is not blocked by it.
- **Per username**, against one name guessed from many addresses: the name's
  failures from all addresses add up and, past ``USER_BACK_OFF.free_failures``,
  make an address wait a short, bounded time (``USER_BACK_OFF.max_delay_s``)
  after *its own* last failure for that name. An address with no failure for
  the name is not held back at all, so a guesser elsewhere can neither refuse
  nor delay the right password typed at a clean address, and the person who
  mistyped waits at most that bound. The price: every new address a guesser
  brings gets one try, which only strong passwords answer; each failure is
  audited (``login-failed``).
- **Per address**, only for names that are no user: past ``ADDRESS_ALLOWANCE``
  such failures, an unknown name is answered without a password hash and
  without an audit event (the caller waits out a hash's time instead, so the
  answer's timing still does not tell which names exist). A spray of random
  names then costs neither CPU nor disk. It never refuses anything: a known
  name from that address goes through the rules above.
- Records of unknown names are kept apart from those of real users, so a spray
  of random names can push only its own records out of the bounded table, never
  a real user's back-off (which would let a guesser reset it).

While an attempt that would be delayed after one more failure is being
checked, the (name, address) waits as if it had failed, so that concurrent
requests cannot slip several guesses through one opening.

A success clears the (name, address) record and takes its failures off the
name's count (they were most likely this person's own typos); the failures
from other addresses stay. Records are forgotten a while after they were last
touched: ``forget_after_s`` of each back-off, under an hour. Each table keeps
at most ``max_entries`` keys and drops the least recently touched one beyond
that.

Invitation links have their own table: a refused link counts against its
address, and past ``INVITATION_BACK_OFF.free_failures`` further refused links
from there are answered 429 without an audit event. A usable link always opens:
its token is a 256-bit secret, checked as cheaply as the refusal itself.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass


@dataclass
class _Record:
    failures: int = 0
    blocked_until: float = 0.0     # monotonic s
    last_failure: float = 0.0      # monotonic s (of a (name, address): the user back-off counts from it)
    touched: float = 0.0           # monotonic s: the last failure, or the last attempt let through


@dataclass(frozen=True)
class BackOff:
    """The back-off of one kind of record."""

    free_failures: int
    base_delay_s: float = 1.0
    max_delay_s: float = 300.0
    forget_after_s: float = 1800.0

    def delay_s(self, failures: int) -> float:
        """Seconds blocked after ``failures`` failures in a row (0 within the allowance)."""
        if failures < self.free_failures:
            return 0.0
        return min(self.max_delay_s, self.base_delay_s * 2.0 ** (failures - self.free_failures))


PAIR_BACK_OFF = BackOff(free_failures=5, max_delay_s=300.0, forget_after_s=1800.0)
USER_BACK_OFF = BackOff(free_failures=10, max_delay_s=30.0, forget_after_s=900.0)
ADDRESS_ALLOWANCE = BackOff(free_failures=20, forget_after_s=600.0)
INVITATION_BACK_OFF = BackOff(free_failures=20, max_delay_s=300.0, forget_after_s=600.0)


class _Table:
    """Records by key, least recently touched first; not locked (its owner locks)."""

    def __init__(self, max_entries: int):
        if max_entries < 1:
            raise ValueError("max_entries must be at least 1")
        self.max_entries = max_entries
        self._records: OrderedDict[Hashable, _Record] = OrderedDict()

    def get(self, key: Hashable, back_off: BackOff, now: float) -> _Record | None:
        record = self._records.get(key)
        if record is not None and now - record.touched > back_off.forget_after_s:
            del self._records[key]
            return None
        return record

    def touch(self, key: Hashable, back_off: BackOff, now: float) -> _Record:
        """The record of ``key``, created if need be, marked as just touched."""
        record = self.get(key, back_off, now)
        if record is None:
            record = self._records[key] = _Record()
            while len(self._records) > self.max_entries:
                self._records.popitem(last=False)
        self._records.move_to_end(key)
        record.touched = now
        return record

    def pop(self, key: Hashable) -> _Record | None:
        return self._records.pop(key, None)

    def __len__(self) -> int:
        return len(self._records)


def _name_key(username: str) -> bytes:
    # A digest, so that a long username costs 32 bytes of memory, not its length.
    return hashlib.sha256(username.encode("utf-8", "surrogatepass")).digest()


def _address_key(address: str | None) -> str:
    return (address or "")[:64]


class AddressBackOff:
    """Failures counted per client address (thread-safe): the refused invitation links."""

    def __init__(self, back_off: BackOff = INVITATION_BACK_OFF, max_entries: int = 10_000,
                 clock: Callable[[], float] = time.monotonic):
        self.back_off = back_off
        self.clock = clock
        self._table = _Table(max_entries)
        self._lock = threading.Lock()

    def retry_after_s(self, address: str | None) -> float:
        """Seconds until the address is past its back-off (0: now)."""
        now = self.clock()
        with self._lock:
            record = self._table.get(_address_key(address), self.back_off, now)
        return 0.0 if record is None else max(0.0, record.blocked_until - now)

    def failed(self, address: str | None) -> None:
        now = self.clock()
        with self._lock:
            record = self._table.touch(_address_key(address), self.back_off, now)
            record.failures += 1
            record.blocked_until = now + self.back_off.delay_s(record.failures)

    def __len__(self) -> int:
        return len(self._table)


class LoginThrottle:
    """Failed-login records (thread-safe); the policy is the module's docstring.

    ``known`` tells whether the username is a user's: the records of real users
    and of unknown names are kept in separate tables, and only unknown names
    count against the address.

    Parameters
    ----------
    max_entries : int
        How many keys each table remembers at most.
    clock : callable
        Monotonic seconds (tests pass a fake clock).
    """

    def __init__(self, pair_back_off: BackOff = PAIR_BACK_OFF, user_back_off: BackOff = USER_BACK_OFF,
                 address_allowance: BackOff = ADDRESS_ALLOWANCE, invitation_back_off: BackOff = INVITATION_BACK_OFF,
                 max_entries: int = 10_000, clock: Callable[[], float] = time.monotonic):
        self.pair_back_off, self.user_back_off, self.address_allowance = pair_back_off, user_back_off, address_allowance
        self.clock = clock
        self._names = {True: _Table(max_entries), False: _Table(max_entries)}
        self._addresses = _Table(max_entries)
        self._lock = threading.Lock()
        self.invitation_refusals = AddressBackOff(invitation_back_off, max_entries, clock)

    def _records(self, username: str, address: str | None, known: bool, now: float):
        table = self._names[known]
        name = _name_key(username)
        pair_key, user_key = ("pair", name, _address_key(address)), ("user", name)
        return (table, pair_key, user_key, table.get(pair_key, self.pair_back_off, now),
                table.get(user_key, self.user_back_off, now))

    def admit(self, username: str, address: str | None, known: bool) -> float:
        """Seconds until a login as ``username`` from ``address`` may be tried; 0: try now (the
        attempt then holds back the other attempts of the same name and address until it ends)."""
        now = self.clock()
        with self._lock:
            table, pair_key, _, pair, user = self._records(username, address, known, now)
            wait = 0.0
            if pair is not None:
                wait = pair.blocked_until - now
                if pair.failures and user is not None:
                    wait = max(wait, pair.last_failure + self.user_back_off.delay_s(user.failures) - now)
            if wait > 0:
                return wait
            next_pair_delay = self.pair_back_off.delay_s((pair.failures if pair else 0) + 1)
            next_user_delay = 0.0 if user is None else self.user_back_off.delay_s(user.failures + 1)
            in_flight_s = max(next_pair_delay, next_user_delay)
            if in_flight_s > 0:
                table.touch(pair_key, self.pair_back_off, now).blocked_until = now + in_flight_s
            return 0.0

    def failed(self, username: str, address: str | None, known: bool) -> None:
        """Count a failed login against the name, the (name, address) and, for an unknown name, the address."""
        now = self.clock()
        with self._lock:
            table, pair_key, user_key, _, _ = self._records(username, address, known, now)
            user = table.touch(user_key, self.user_back_off, now)
            user.failures += 1
            pair = table.touch(pair_key, self.pair_back_off, now)
            pair.failures += 1
            pair.last_failure = now
            pair.blocked_until = now + self.pair_back_off.delay_s(pair.failures)
            if not known:
                self._addresses.touch(_address_key(address), self.address_allowance, now).failures += 1

    def succeeded(self, username: str, address: str | None) -> None:
        """A user's correct password: the (name, address) starts afresh, its failures leave the name's count."""
        now = self.clock()
        with self._lock:
            table, pair_key, user_key, _, user = self._records(username, address, True, now)
            pair = table.pop(pair_key)
            if user is not None and pair is not None:
                user.failures -= min(user.failures, pair.failures)
                if user.failures == 0:
                    table.pop(user_key)

    def hashes_unknown_names(self, address: str | None) -> bool:
        """Whether an unknown name from ``address`` still gets a password hash (and an audit event)."""
        now = self.clock()
        with self._lock:
            record = self._addresses.get(_address_key(address), self.address_allowance, now)
        return record is None or record.failures < self.address_allowance.free_failures

    def __len__(self) -> int:
        return len(self._names[True]) + len(self._names[False]) + len(self._addresses)


def retry_after_header(seconds: float) -> str:
    """``Retry-After`` in whole seconds, rounded up (at least 1)."""
    return str(max(1, math.ceil(seconds)))
