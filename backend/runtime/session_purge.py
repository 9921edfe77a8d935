"""The periodic deletion of login sessions that expired or went idle."""

from __future__ import annotations

import asyncio
import logging
from datetime import timedelta

from sqlalchemy.orm import Session, sessionmaker

from backend.core.config import Settings
from backend.services import auth

log = logging.getLogger(__name__)


async def purge_sessions(sessions: sessionmaker[Session], settings: Settings) -> None:
    """Every ``settings.session_purge_interval_s``, starting now: delete ended sessions."""
    idle_timeout = timedelta(minutes=settings.session_idle_minutes)

    def purge() -> int:
        with sessions() as session:
            return auth.purge_expired(session, idle_timeout=idle_timeout)

    while True:
        purged = await asyncio.to_thread(purge)
        if purged:
            log.info("%d ended login session(s) deleted", purged)
        await asyncio.sleep(settings.session_purge_interval_s)
