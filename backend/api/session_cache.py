"""Resolved sessions kept in memory, for the paths that must not wait on the database.

E-stop, fault reset and websocket handshakes look a token up here. An entry
younger than ``TTL_S`` (and than the idle timeout) answers at once; once older
than half of that, it is also refreshed in the background, so a token in use
(an open dashboard calls :meth:`keep_fresh`) never waits for the database. A
missing or expired entry is resolved from the database on the cache's own
threads — never on the event loop, and never in the shared threadpool where
logins and other requests queue; an urgent lookup (an e-stop's, a fault
reset's) has threads of its own, so handshakes with unknown tokens queued on
the others do not delay it. So a user logged out, disabled or demoted keeps
what the cache knew for at most ``TTL_S`` seconds on these paths (e-stop and
fault reset only; every other command re-checks the database).

A lookup only reads: it never waits for another connection's write lock
(the database is in WAL mode). Each answer is a use of the session: a lookup
notes it through :func:`backend.services.auth.resolve` (``store=False``), an
answer from memory through :func:`backend.services.session_use.touch`, so the
idle timeout counts from these requests too; the uses are stored by the next
other request of the session or by the periodic purge.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import timedelta

from backend.core.security import hash_token
from backend.db.models import utcnow
from backend.services import auth, session_use

TTL_S = 10.0
MAX_ENTRIES = 4096
LOOKUP_THREADS = 4
URGENT_THREADS = 2          # an e-stop's lookup never queues behind one fault reset's

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SessionUser:
    """What the cache knows of a session's user (enough for :func:`auth.has_role`)."""

    id: int | None
    username: str
    role: str
    disabled: bool = False
    invitation_id: int | None = None     # a guest's session, opened by this invitation (no user id)


class SessionCache:
    """Parameters
    ----------
    sessionmaker : callable
        Opens a database session.
    idle_timeout : timedelta
        A session unused this long has ended (as for every other request).
    ttl_s : float
        How long a resolved token is trusted without the database, seconds (at most
        the idle timeout: an entry trusted longer could outlive a session left unused).
    clock : callable
        Monotonic seconds (tests pass a fake clock).
    """

    def __init__(self, sessionmaker, idle_timeout: timedelta, ttl_s: float = TTL_S,
                 clock: Callable[[], float] = time.monotonic):
        self.sessionmaker = sessionmaker
        self.idle_timeout = idle_timeout
        self.ttl_s = min(ttl_s, idle_timeout.total_seconds())
        self.clock = clock
        self._entries: dict[str, tuple[float, SessionUser | None]] = {}
        self._refreshing: set[str] = set()
        self._executor = ThreadPoolExecutor(LOOKUP_THREADS, thread_name_prefix="session-lookup")
        self._urgent = ThreadPoolExecutor(URGENT_THREADS, thread_name_prefix="session-lookup-urgent")

    def cached(self, token: str) -> tuple[bool, SessionUser | None]:
        """``(known, user)``: whether a fresh entry exists, and its user (None: no session)."""
        entry = self._entries.get(hash_token(token))
        if entry is None or self.clock() - entry[0] > self.ttl_s:
            return False, None
        return True, entry[1]

    async def resolve(self, token: str | None, urgent: bool = False) -> SessionUser | None:
        """The user behind ``token`` (None: no valid session), from memory when fresh;
        ``urgent`` looks a missing entry up on the urgent threads."""
        if not token:
            return None
        known, user = self.cached(token)
        if known:
            if user is not None:
                session_use.touch(hash_token(token), utcnow())
            self.keep_fresh(token)
            return user
        executor = self._urgent if urgent else self._executor
        return await asyncio.get_running_loop().run_in_executor(executor, self.lookup, token)

    def keep_fresh(self, token: str) -> None:
        """Refresh ``token``'s entry in the background once it is older than half ``ttl_s``
        (call from the event loop)."""
        key = hash_token(token)
        entry = self._entries.get(key)
        if key in self._refreshing or (entry is not None and self.clock() - entry[0] <= self.ttl_s / 2):
            return
        self._refreshing.add(key)
        refresh = asyncio.get_running_loop().run_in_executor(self._executor, self.lookup, token)
        refresh.add_done_callback(lambda done: self._refreshed(key, done))

    def _refreshed(self, key: str, done) -> None:
        self._refreshing.discard(key)
        if not done.cancelled() and done.exception() is not None:
            log.warning("a session refresh failed (%s); the entry expires as usual", done.exception())

    def lookup(self, token: str) -> SessionUser | None:
        """Resolve ``token`` from the database, reading only, and remember the answer."""
        with self.sessionmaker() as session:
            user = auth.resolve(session, token, idle_timeout=self.idle_timeout, store=False)
            found = None if user is None else SessionUser(user.id, user.username, user.role, user.disabled,
                                                          getattr(user, "invitation_id", None))
        self._remember(hash_token(token), found)
        return found

    def forget_user(self, user_id: int, ended: bool) -> None:
        """What the cache knows of ``user_id``'s sessions is out of date: ``ended`` (their
        sessions were revoked: disabled, a new password) answers "no session" at once, on
        these paths too; otherwise (a new role) the next lookup reads the database."""
        now = self.clock()
        for key, (_, user) in list(self._entries.items()):
            if user is not None and user.id == user_id:
                if ended:
                    self._entries[key] = (now, None)
                else:
                    self._entries.pop(key, None)

    def _remember(self, key: str, user: SessionUser | None) -> None:
        now = self.clock()
        if len(self._entries) >= MAX_ENTRIES:
            self._entries = {k: v for k, v in self._entries.items() if now - v[0] <= self.ttl_s}
            if len(self._entries) >= MAX_ENTRIES:
                self._entries = {}
        self._entries[key] = (now, user)

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)
        self._urgent.shutdown(wait=False, cancel_futures=True)
