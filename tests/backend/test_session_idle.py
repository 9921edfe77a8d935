"""The idle timeout counts from a session's last request.

``last_seen`` is stored at most once a minute; the uses in between are kept in
memory (:mod:`backend.services.session_use`) and counted, by the services, the
session cache of the e-stop path and the purge alike. The services' ``now`` is
moved on by hand; the cache's tests use a short idle timeout and wait.
"""

from __future__ import annotations

import asyncio
import time
from datetime import timedelta

import pytest
from sqlalchemy import select

from backend.db.models import InvitationSession, LoginSession, User
from backend.services import auth, invitations
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker

IDLE = timedelta(minutes=1)


@pytest.fixture
def backend(tmp_path):
    with app_without_worker(tmp_path / "data") as client:
        yield client


def _login(client) -> str:
    response = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
    client.cookies.clear()
    return response.json()["token"]


def test_a_session_used_every_20_s_never_ends_and_one_unused_for_the_timeout_does(backend):
    token = _login(backend)
    with backend.app.state.sessionmaker() as session:
        start = session.scalars(select(LoginSession)).one().created_at
        for seconds in range(20, 20 * 31, 20):                       # ten minutes of use
            assert auth.resolve(session, token, now=start + timedelta(seconds=seconds), idle_timeout=IDLE), seconds
        last = start + timedelta(seconds=600)
        # unused for less than the timeout since the last request: still open
        assert auth.resolve(session, token, now=last + timedelta(seconds=59), idle_timeout=IDLE)
        last += timedelta(seconds=59)
        # unused for more than the timeout: ended
        assert auth.resolve(session, token, now=last + timedelta(seconds=61), idle_timeout=IDLE) is None


def test_a_guest_session_used_every_20_s_never_ends(backend):
    with backend.app.state.sessionmaker() as session:
        invited = invitations.create(session, session.get(User, 1), "sponsor", timedelta(hours=2))
        token, _guest = invitations.redeem(session, invited.token, "192.0.2.1", timedelta(hours=2))
        start = session.scalars(select(InvitationSession)).one().created_at
        for seconds in range(20, 20 * 31, 20):
            assert auth.resolve(session, token, now=start + timedelta(seconds=seconds), idle_timeout=IDLE), seconds
        assert auth.resolve(session, token, now=start + timedelta(seconds=600 + 61), idle_timeout=IDLE) is None


def test_the_purge_keeps_a_session_used_since_its_last_stored_use(backend):
    token = _login(backend)
    with backend.app.state.sessionmaker() as session:
        start = session.scalars(select(LoginSession)).one().created_at
        assert auth.resolve(session, token, now=start + timedelta(seconds=50), idle_timeout=IDLE)
        assert auth.purge_expired(session, now=start + timedelta(seconds=70), idle_timeout=IDLE) == 0
        assert auth.resolve(session, token, now=start + timedelta(seconds=90), idle_timeout=IDLE)
        assert auth.purge_expired(session, now=start + timedelta(seconds=90 + 61), idle_timeout=IDLE) == 1


def test_the_session_cache_counts_its_answers_as_uses(tmp_path):
    """E-stops answered from the cache keep the session open for every other request."""
    with app_without_worker(tmp_path / "data", session_idle_minutes=0.05) as client:     # 3 s
        token = _login(client)
        cache = client.app.state.estop_path.sessions
        headers = {"Authorization": f"Bearer {token}"}

        async def use_for(seconds: float) -> None:
            deadline = time.monotonic() + seconds
            while time.monotonic() < deadline:
                assert await cache.resolve(token, urgent=True) is not None
                await asyncio.sleep(0.5)

        asyncio.run(use_for(4.5))                  # longer than the idle timeout, through the cache only
        assert client.get("/api/auth/me", headers=headers).status_code == 200
        time.sleep(3.5)                            # then unused for longer than the timeout
        assert asyncio.run(cache.resolve(token, urgent=True)) is None
        assert client.get("/api/auth/me", headers=headers).status_code == 401
