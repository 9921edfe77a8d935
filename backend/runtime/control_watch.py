"""The control watch: a holder who has left loses control, and the box holds.

Every ``PERIOD_S`` it looks at the holder of control and their login sessions:

- **expired or idle**: none of their sessions is still valid (past its lifetime,
  or unused for ``session_idle_minutes`` counted from its latest request as
  :mod:`backend.services.session_use` knows it, or deleted);
- **pages closed**: a socket of theirs (telemetry, commands, the 3D view: the
  session's socket slots, :mod:`backend.api.socket_quota`) was open while they
  held control, and none has been for ``control_socket_watchdog_s``: the browser
  was closed or lost its network. A holder who never opened a page (a script
  through the API) is watched by the session timeouts alone.

Either way :func:`backend.services.control_handover.session_ended` holds the box
(motion cancelled, pressure unchanged) and releases control, audited and told
to every page. The watch also ends a request for control whose time is up.
Logout releases at once (``POST /api/auth/logout``), without waiting for it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import select

from backend.api.socket_quota import quota_of
from backend.db.models import LoginSession, User, utcnow
from backend.services import control, control_handover, session_use

log = logging.getLogger(__name__)

PERIOD_S = 1.0


@dataclass
class HolderSessions:
    """The holder of control and their login sessions as the database has them."""

    user_id: int
    since: datetime              # the lease's start: a new lease of the same holder is watched afresh
    keys: list[str]              # token hashes of their sessions (the socket quota's keys)
    ended: str | None            # why none is valid any more, None while one is


def _why_ended(sessions: list[LoginSession], now: datetime, idle_timeout: timedelta) -> str | None:
    if not sessions:
        return "sessions ended"
    idle = False
    for login_session in sessions:
        if login_session.expires_at <= now:
            continue
        if now - session_use.last_use(login_session.token_hash, login_session.last_seen) < idle_timeout:
            return None
        idle = True
    return f"idle for {idle_timeout.total_seconds() / 60:g} min" if idle else "session expired"


class ControlWatch:
    """What the watch remembers of the lease between looks: whether its holder's pages were seen
    open, since when none is. A lease claimed anew (even by the same holder, between two looks)
    starts afresh."""

    def __init__(self, app):
        self.app, self.state = app, app.state
        self.lease: tuple[int, datetime] | None = None     # (holder, since) of the lease watched
        self.seen_socket = False                 # a socket of the holder's was open while they held control
        self.alone_since: float | None = None    # monotonic time since when none is

    def survey(self) -> HolderSessions | None:
        """In a thread: lapse a request that is due; the holder and their sessions."""
        state = self.state
        idle_timeout = timedelta(minutes=state.settings.session_idle_minutes)
        with state.sessionmaker() as session:
            control_handover.lapse_due(state.handover, session)
            lease = control.lease(session)
            if lease is None:
                return None
            sessions = list(session.scalars(select(LoginSession).where(LoginSession.user_id == lease.holder_id)))
            return HolderSessions(lease.holder_id, lease.since, [s.token_hash for s in sessions],
                                  _why_ended(sessions, utcnow(), idle_timeout))

    def verdict(self, holder: HolderSessions | None, now: float) -> str | None:
        """On the event loop (the socket quota's): why the holder has left, or None."""
        lease = None if holder is None else (holder.user_id, holder.since)
        if lease != self.lease:
            self.lease = lease
            self.seen_socket, self.alone_since = False, None
        if holder is None:
            return None
        if holder.ended is not None:
            return holder.ended
        quota = quota_of(self.app)
        if any(quota.open_sockets(key) > 0 for key in holder.keys):
            self.seen_socket, self.alone_since = True, None
            return None
        if not self.seen_socket:
            return None
        if self.alone_since is None:
            self.alone_since = now
        watchdog_s = self.state.settings.control_socket_watchdog_s
        if now - self.alone_since >= watchdog_s:
            return f"no page open for {watchdog_s:g} s"
        return None

    def release(self, holder: HolderSessions, cause: str) -> None:
        """In a thread: hold the box and release control, if the lease looked at is still the one."""
        state = self.state
        with state.sessionmaker() as session, state.handover.lock:
            lease = control.lease(session)
            if lease is None or (lease.holder_id, lease.since) != (holder.user_id, holder.since):
                return                       # released, or claimed anew, since the look
            user = session.get(User, holder.user_id)
            if user is not None and control_handover.session_ended(state.handover, state.bridge, session, user,
                                                                   cause):
                log.warning("control taken from %s (%s): the box holds", user.username, cause)

    async def run(self) -> None:
        while True:
            holder = await asyncio.to_thread(self.survey)
            cause = self.verdict(holder, time.monotonic())
            if cause is not None:
                await asyncio.to_thread(self.release, holder, cause)
            await asyncio.sleep(PERIOD_S)
