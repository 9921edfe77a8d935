"""Failed logins back off per (username, address) and per username, never locking the right
password out for other names' failures; unknown names cost no hash past an address's allowance;
invitation links are not held back by failed logins; audit events stay small whatever a client sends."""

from __future__ import annotations

import json
import secrets

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from backend.core import login_throttle
from backend.core.login_throttle import BackOff, LoginThrottle
from backend.db.models import Event
from backend.services import audit
from backend.services import auth as auth_service
from backend.services import users
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker

class FakeClock:
    def __init__(self):
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


# ---- the throttle itself ----------------------------------------------------------------------
def test_five_failures_are_free_then_the_delay_doubles_for_that_name_from_that_address():
    clock = FakeClock()
    throttle = LoginThrottle(clock=clock)
    for _ in range(4):
        throttle.failed("admin", "10.0.0.1", known=True)
        assert throttle.admit("admin", "10.0.0.1", known=True) == 0
    waits = []
    for _ in range(4):
        throttle.failed("admin", "10.0.0.1", known=True)
        waits.append(throttle.admit("admin", "10.0.0.1", known=True))
        clock.now += waits[-1]                       # wait it out, then fail again
    assert waits == [1.0, 2.0, 4.0, 8.0]
    throttle.failed("admin", "10.0.0.1", known=True)
    assert throttle.admit("admin", "10.0.0.1", known=True) == 16.0
    assert throttle.admit("admin", "10.0.0.2", known=True) == 0      # another address is not held back
    assert throttle.admit("operator", "10.0.0.1", known=True) == 0   # nor another name from this one


def test_the_delay_is_capped_and_a_success_clears_the_name_from_that_address():
    clock = FakeClock()
    throttle = LoginThrottle(pair_back_off=BackOff(free_failures=1, max_delay_s=60.0), clock=clock)
    for _ in range(20):
        throttle.failed("op", None, known=True)
    assert throttle.admit("op", None, known=True) == 60.0
    throttle.succeeded("op", None)
    assert throttle.admit("op", None, known=True) == 0


def test_one_name_guessed_from_many_addresses_slows_down_only_addresses_that_failed_and_briefly():
    clock = FakeClock()
    throttle = LoginThrottle(clock=clock)
    throttle.failed("admin", "10.9.9.9", known=True)                  # the admin mistyped once
    for i in range(1000):
        throttle.failed("admin", f"10.1.{i // 256}.{i % 256}", known=True)
    guesser = throttle.admit("admin", "10.1.0.1", known=True)
    mistyped = throttle.admit("admin", "10.9.9.9", known=True)
    assert 0 < guesser <= login_throttle.USER_BACK_OFF.max_delay_s
    assert 0 < mistyped <= login_throttle.USER_BACK_OFF.max_delay_s
    assert throttle.admit("admin", "10.2.0.1", known=True) == 0      # a clean address is never held back
    clock.now += login_throttle.USER_BACK_OFF.max_delay_s
    assert throttle.admit("admin", "10.9.9.9", known=True) == 0


def test_an_attempt_in_flight_holds_back_the_next_one_of_that_name_and_address():
    throttle = LoginThrottle(clock=FakeClock())
    for _ in range(5):
        throttle.failed("admin", "10.0.0.1", known=True)
    throttle.failed("admin", "10.0.0.1", known=True)
    throttle.clock.now += 2.0
    assert throttle.admit("admin", "10.0.0.1", known=True) == 0
    assert throttle.admit("admin", "10.0.0.1", known=True) > 0       # a concurrent guess waits for it
    throttle.succeeded("admin", "10.0.0.1")
    assert throttle.admit("admin", "10.0.0.1", known=True) == 0


def test_a_success_takes_only_its_own_addresses_failures_off_the_name():
    throttle = LoginThrottle(user_back_off=BackOff(free_failures=3, max_delay_s=30.0), clock=FakeClock())
    for address in ("10.0.0.1", "10.0.0.2", "10.0.0.3"):
        throttle.failed("admin", address, known=True)
    throttle.failed("admin", "10.0.0.4", known=True)
    throttle.failed("admin", "10.0.0.4", known=True)
    throttle.succeeded("admin", "10.0.0.4")
    assert throttle.admit("admin", "10.0.0.1", known=True) > 0       # three failures elsewhere still count


def test_an_address_spraying_unknown_names_stops_being_hashed_but_refuses_no_user():
    throttle = LoginThrottle(clock=FakeClock())
    for i in range(20):
        throttle.failed(f"user{i}", "10.0.0.9", known=False)
    assert not throttle.hashes_unknown_names("10.0.0.9")
    assert throttle.hashes_unknown_names("10.0.0.8")
    assert throttle.admit("somebody-new", "10.0.0.9", known=False) == 0
    assert throttle.admit("admin", "10.0.0.9", known=True) == 0


def test_records_are_forgotten_and_bounded_and_a_spray_does_not_push_out_a_users_record():
    clock = FakeClock()
    throttle = LoginThrottle(max_entries=100, clock=clock)
    for _ in range(6):
        throttle.failed("admin", None, known=True)
    assert throttle.admit("admin", None, known=True) > 0
    clock.now += login_throttle.PAIR_BACK_OFF.forget_after_s + 1
    assert throttle.admit("admin", None, known=True) == 0
    for _ in range(6):
        throttle.failed("admin", "10.0.0.1", known=True)
    for i in range(1000):
        throttle.failed("x" * 10_000 + str(i), f"10.1.{i // 256}.{i % 256}", known=False)
    assert len(throttle) <= 3 * 100
    assert throttle.admit("admin", "10.0.0.1", known=True) > 0
    assert len(throttle.invitation_refusals) == 0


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


def _flood(client, count=70) -> list[int]:
    """Wrong logins with random usernames, as a guesser spraying names would send: their statuses."""
    return [_login(client, "wrong password", username="guess-" + secrets.token_hex(6)).status_code
            for _ in range(count)]


def _counting_hashes(monkeypatch) -> list:
    hashed = []
    real_verify = auth_service.verify_password
    monkeypatch.setattr(auth_service, "verify_password", lambda *a: hashed.append(1) or real_verify(*a))
    return hashed


def test_the_sixth_guess_is_refused_without_hashing(client, monkeypatch):
    hashed = _counting_hashes(monkeypatch)
    for _ in range(5):
        assert _login(client, "wrong password").status_code == 401
    assert len(hashed) == 5
    events = _events(client)
    refused = _login(client, ADMIN_PASSWORD)                # even the right password waits, from here
    assert refused.status_code == 429
    assert int(refused.headers["retry-after"]) >= 1
    assert len(hashed) == 5                                  # no scrypt for a throttled attempt
    assert _events(client) == events                         # and nothing written


def test_a_guesser_of_one_name_waits_and_the_user_elsewhere_logs_in(client):
    for _ in range(5):
        assert _login(client, "wrong password").status_code == 401
    assert _login(client, ADMIN_PASSWORD).status_code == 429
    elsewhere = TestClient(client.app, client=("192.0.2.44", 50000))
    assert _login(elsewhere, ADMIN_PASSWORD).status_code == 200


def test_a_success_resets_the_count(client):
    for _ in range(4):
        assert _login(client, "wrong password").status_code == 401
    assert _login(client, ADMIN_PASSWORD).status_code == 200
    for _ in range(4):
        assert _login(client, "wrong password").status_code == 401
    assert _login(client, ADMIN_PASSWORD).status_code == 200


def test_a_flood_of_random_names_does_not_lock_out_the_right_password(client):
    _flood(client)
    assert _login(client, ADMIN_PASSWORD).status_code == 200


def test_past_the_allowance_unknown_names_cost_neither_a_hash_nor_an_event(client, monkeypatch):
    assert set(_flood(client)) == {401}
    hashed, events = _counting_hashes(monkeypatch), _events(client)
    assert set(_flood(client, 10)) == {401}                  # answered as a wrong password would be
    assert hashed == [] and _events(client) == events


def test_an_invitation_link_opens_after_a_flood_of_failed_logins(client):
    admin = {"Authorization": "Bearer " + _login(client, ADMIN_PASSWORD).json()["token"]}
    token = client.post("/api/invitations", headers=admin, json={"label": "sponsor", "hours": 24}).json()["token"]
    _flood(client)
    assert client.get(f"/invite/{token}").status_code == 200
    assert client.post(f"/invite/{token}", follow_redirects=False).status_code == 303


def test_made_up_links_back_off_without_audit_but_a_real_link_still_opens(client):
    admin = {"Authorization": "Bearer " + _login(client, ADMIN_PASSWORD).json()["token"]}
    token = client.post("/api/invitations", headers=admin, json={"label": "sponsor", "hours": 24}).json()["token"]
    statuses = [client.post(f"/invite/{secrets.token_urlsafe(32)}", follow_redirects=False).status_code
                for _ in range(30)]
    assert statuses.index(429) >= 10 and set(statuses) == {404, 429}
    events = _events(client)
    refused = client.post(f"/invite/{secrets.token_urlsafe(32)}", follow_redirects=False)
    assert refused.status_code == 429 and int(refused.headers["retry-after"]) >= 1
    assert _events(client) == events                         # a refusal past the allowance writes nothing
    assert client.post(f"/invite/{token}", follow_redirects=False).status_code == 303


def test_behind_a_proxy_a_remote_guesser_does_not_lock_out_the_operator(client):
    """Every request comes from the proxy's 127.0.0.1; the guesser's own address is in X-Forwarded-For."""
    with client.app.state.sessionmaker() as session:
        users.create_user(session, "operator7", "operator7-password", role="operator")
    guesser = {"X-Forwarded-For": "203.0.113.9"}

    untrusted = TestClient(client.app, client=("127.0.0.1", 50000))     # serve without --trusted-proxy
    for _ in range(70):
        untrusted.post("/api/auth/login", headers=guesser,
                       json={"username": "guess-" + secrets.token_hex(6), "password": "wrong password"})
    for _ in range(5):
        untrusted.post("/api/auth/login", headers=guesser, json={"username": "operator7", "password": "guess"})
    assert _login(untrusted, ADMIN_PASSWORD).status_code == 200
    # The guesser's target is held back at the proxy's address, which is everybody's here.
    assert _login(untrusted, "operator7-password", username="operator7").status_code == 429

    trusted = TestClient(ProxyHeadersMiddleware(client.app, trusted_hosts="127.0.0.1"),   # --trusted-proxy
                         client=("127.0.0.1", 50000))
    for _ in range(5):
        trusted.post("/api/auth/login", headers=guesser, json={"username": "operator7", "password": "guess"})
    assert trusted.post("/api/auth/login", headers=guesser,
                        json={"username": "operator7", "password": "operator7-password"}).status_code == 429
    assert trusted.post("/api/auth/login", headers={"X-Forwarded-For": "198.51.100.7"},
                        json={"username": "operator7", "password": "operator7-password"}).status_code == 200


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


def test_an_unknown_name_waits_out_its_hash_time_without_holding_a_database_connection(client, monkeypatch):
    """The wait that stands in for a skipped hash must not hold one of the pool's few
    connections, or a spray of names exhausts the pool and every request waits behind it."""
    _flood(client, login_throttle.ADDRESS_ALLOWANCE.free_failures)       # past the allowance: no more hashes
    pool = client.app.state.sessionmaker.kw["bind"].pool
    held = []
    monkeypatch.setattr(auth_service, "password_check_s", lambda: held.append(pool.checkedout()) or 0.0)
    assert _login(client, "wrong password", username="guess-" + secrets.token_hex(6)).status_code == 401
    assert held == [0]
