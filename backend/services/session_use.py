"""When each session was last used, as this process saw it.

A session's stored ``last_seen`` (login and invitation sessions alike) is
written at most once per :data:`backend.services.auth.LAST_SEEN_RESOLUTION`, so
that requests do not each write, and not at all by the paths that must not
wait on the database (an e-stop's session lookup, a session cache hit). Alone
it may lag the last request, and an idle timeout counted from it would end a
session in use. So the time of every session's latest request is also kept
here, and the idle timeout counts from it.

An entry refines the stored value it was recorded against: when the stored
``last_seen`` no longer is that value (written by another process, or changed
by hand), the stored value is taken as it is. :func:`unstored` and
:func:`stored` let the periodic purge write the uses only this memory knows
before it deletes idle sessions, which keeps the memory small too. A restart
forgets what was not stored yet: at most the last minute's uses, or the
purge interval's for sessions used only on those paths.
"""

from __future__ import annotations

import threading
from datetime import datetime

_lock = threading.Lock()
# token hash -> (the stored last_seen the entry refines, None: whatever is stored; the latest use)
_uses: dict[str, tuple[datetime | None, datetime]] = {}


def _refines(entry: tuple[datetime | None, datetime] | None, stored: datetime) -> bool:
    return entry is not None and (entry[0] is None or entry[0] == stored)


def last_use(token_hash: str, stored: datetime) -> datetime:
    """The latest use of the session whose stored ``last_seen`` is ``stored``."""
    with _lock:
        entry = _uses.get(token_hash)
    return max(entry[1], stored) if _refines(entry, stored) else stored


def record(token_hash: str, stored: datetime, when: datetime) -> None:
    """A use at ``when`` of the session whose stored ``last_seen`` is now ``stored``."""
    with _lock:
        entry = _uses.get(token_hash)
        latest = max(entry[1], when) if _refines(entry, stored) else when
        if latest > stored:
            _uses[token_hash] = (stored, latest)
        else:
            _uses.pop(token_hash, None)        # the stored value says it all


def touch(token_hash: str, when: datetime) -> None:
    """A use seen without the database (a session cache hit)."""
    with _lock:
        entry = _uses.get(token_hash)
        if entry is None:
            _uses[token_hash] = (None, when)
        elif when > entry[1]:
            _uses[token_hash] = (entry[0], when)


def forget(token_hash: str) -> None:
    """The session has ended."""
    with _lock:
        _uses.pop(token_hash, None)


def unstored() -> list[tuple[str, datetime | None, datetime]]:
    """``(token hash, the stored last_seen it refines or None, latest use)`` of every use not
    stored yet: write the latest over that stored value (over any older one, for None)."""
    with _lock:
        return [(key, entry[0], entry[1]) for key, entry in _uses.items()]


def stored(token_hash: str, was: datetime | None, latest: datetime) -> None:
    """An entry of :func:`unstored` has been written: what the memory still holds is only
    the uses that came since."""
    with _lock:
        entry = _uses.get(token_hash)
        if entry is None or entry[0] != was:
            return
        if entry[1] > latest:
            _uses[token_hash] = (latest if was is not None else None, entry[1])
        else:
            del _uses[token_hash]
