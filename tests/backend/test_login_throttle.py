"""Item 11: failed logins back off per username and per address, at no hashing cost;
audit events stay small whatever a client sends."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import func, select

from backend.core.login_throttle import BackOff, LoginThrottle
from backend.db.models import Event
from backend.services import audit
from backend.services import auth as auth_service
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker


class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


# ---- the throttle itself ----------------------------------------------------------------------
def test_five_failures_are_free_then_the_delay_doubles():
    clock = FakeClock()
    throttle = LoginThrottle(clock=clock)
    for _ in range(4):
        throttle.failed("admin", "10.0.0.1")
        assert throttle.retry_after_s("admin", "10.0.0.1") == 0
    waits = []
    for _ in range(4):
        throttle.failed("admin", "10.0.0.1")
        waits.append(throttle.retry_after_s("admin", "10.0.0.1"))
        clock.now += waits[-1]                       # wait it out, then fail again
    assert waits == [1.0, 2.0, 4.0, 8.0]
    throttle.failed("admin", "10.0.0.1")
    assert throttle.retry_after_s("admin", "10.0.0.2") == 16.0    # the username, from any address


def test_the_delay_is_capped_and_a_success_clears_the_username():
    clock = FakeClock()
    throttle = LoginThrottle(user_back_off=BackOff(free_failures=1, max_delay_s=60.0), clock=clock)
    for _ in range(20):
        throttle.failed("op", None)
    assert throttle.retry_after_s("op", None) == 60.0
    throttle.succeeded("op")
    assert throttle.retry_after_s("op", None) == 0


def test_an_address_spraying_usernames_is_blocked():
    throttle = LoginThrottle(clock=FakeClock())
    for i in range(20):
        throttle.failed(f"user{i}", "10.0.0.9")
    assert throttle.retry_after_s("somebody-new", "10.0.0.9") > 0
    assert throttle.retry_after_s("somebody-new", "10.0.0.8") == 0


def test_records_are_forgotten_and_bounded():
    clock = FakeClock()
    throttle = LoginThrottle(max_entries=100, forget_after_s=600.0, clock=clock)
    for _ in range(6):
        throttle.failed("admin", None)
    clock.now += 601.0
    assert throttle.retry_after_s("admin", None) == 0
    for i in range(1000):
        throttle.failed("x" * 10_000 + str(i), f"10.1.{i // 256}.{i % 256}")
    assert len(throttle) <= 100


# ---- through the API --------------------------------------------------------------------------
@pytest.fixture
def client(tmp_path):
    with app_without_worker(tmp_path / "data") as test_client:
        yield test_client


def _login(client, password, username="admin"):
    return client.post("/api/auth/login", json={"username": username, "password": password})


def _events(client) -> int:
    with client.app.state.sessionmaker() as session:
        return session.scalar(select(func.count()).select_from(Event))


def test_the_sixth_guess_is_refused_without_hashing(client, monkeypatch):
    hashed = []
    real_verify = auth_service.verify_password
    monkeypatch.setattr(auth_service, "verify_password", lambda *a: hashed.append(1) or real_verify(*a))
    for _ in range(5):
        assert _login(client, "wrong password").status_code == 401
    assert len(hashed) == 5
    events = _events(client)
    refused = _login(client, ADMIN_PASSWORD)                # even the right password waits
    assert refused.status_code == 429
    assert int(refused.headers["retry-after"]) >= 1
    assert len(hashed) == 5                                  # no scrypt for a throttled attempt
    assert _events(client) == events                         # and nothing written


def test_a_success_resets_the_count(client):
    for _ in range(4):
        assert _login(client, "wrong password").status_code == 401
    assert _login(client, ADMIN_PASSWORD).status_code == 200
    for _ in range(4):
        assert _login(client, "wrong password").status_code == 401
    assert _login(client, ADMIN_PASSWORD).status_code == 200


# ---- audit events are bounded -----------------------------------------------------------------
def test_a_huge_username_makes_a_small_audit_event(client):
    huge = "u" * 5_000_000
    with client.app.state.sessionmaker() as session:
        with pytest.raises(auth_service.AuthenticationFailed):
            auth_service.login(session, huge, "whatever")
        event = session.scalars(select(Event).order_by(Event.id.desc())).first()
    assert event.kind == "login-failed"
    assert len(event.message) <= audit.MAX_TEXT_CHARS
    assert len(json.dumps(event.data).encode()) <= audit.MAX_DATA_BYTES + 100


def test_audit_data_strings_and_totals_are_capped():
    assert audit.bounded_data(None) is None
    small = {"username": "op", "n": 3, "nested": {"list": [1, "two"]}}
    assert audit.bounded_data(small) == small
    cut = audit.bounded_data({"username": "a" * 5000})["username"]
    assert len(cut) == audit.MAX_TEXT_CHARS and cut.endswith("…")
    many = audit.bounded_data({"params": ["b" * 1000] * 100})
    assert many["truncated"] is True
    assert len(json.dumps(many).encode()) <= audit.MAX_DATA_BYTES + 100
