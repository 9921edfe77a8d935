"""What each role reads of the audit log (``GET /api/events``).

A viewer (a guest too) reads the test's own events without addresses, never a
failed login (whose typed username it would show), a login, an account's
change or an invitation; an operator reads all but failed logins, without
addresses; an admin reads everything as recorded. A backend without a worker
is enough: the events are made through the services.
"""

from __future__ import annotations

from datetime import timedelta

import pytest

from backend.db.models import User
from backend.services import audit, auth, invitations
from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker

PASSWORD = "events-visibility-password-1"
GUEST_ADDRESS = "203.0.113.7"
REMOTE_CLIENT = "198.51.100.20:50123"
TYPED_AT_LOGIN = "my-secret-passphrase"          # a password typed in the username field


@pytest.fixture(scope="module")
def backend(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("events") / "data") as client:
        tokens = {"admin": _login(client, "admin", ADMIN_PASSWORD)}
        for name, role in (("operator1", "operator"), ("viewer1", "viewer")):
            created = client.post("/api/users", headers=_bearer(tokens["admin"]),
                                  json={"username": name, "password": PASSWORD, "role": role})
            assert created.status_code == 201, created.text
            tokens[name] = _login(client, name, PASSWORD)
        assert client.post("/api/auth/login", json={"username": TYPED_AT_LOGIN, "password": "x" * 12}) \
            .status_code == 401
        with client.app.state.sessionmaker() as session:
            admin = session.get(User, 1)
            invited = invitations.create(session, admin, "sponsor", timedelta(hours=1))
            tokens["guest"], _guest = invitations.redeem(session, invited.token, GUEST_ADDRESS, timedelta(hours=1))
            audit.record(session, "command", f"gateway {REMOTE_CLIENT} session s-1: step",
                         data={"method": "step", "params": {}, "client": REMOTE_CLIENT, "session": "s-1"})
            audit.record(session, "command", "operator1: cancel", user=auth.resolve(session, tokens["operator1"]),
                         data={"method": "cancel", "params": {}})
        yield client, tokens


def _bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def _login(client, username: str, password: str) -> str:
    response = client.post("/api/auth/login", json={"username": username, "password": password})
    client.cookies.clear()
    assert response.status_code == 200, response.text
    return response.json()["token"]


def _read(backend, who: str, **params) -> list[dict]:
    client, tokens = backend
    response = client.get("/api/events", headers=_bearer(tokens[who]), params={"limit": 1000, **params})
    assert response.status_code == 200, response.text
    return response.json()


def _shows_an_address(event: dict) -> bool:
    text = repr(event)
    return GUEST_ADDRESS in text or REMOTE_CLIENT in text


def test_an_admin_reads_every_event_as_recorded(backend):
    events = _read(backend, "admin")
    kinds = {e["kind"] for e in events}
    assert {"login", "login-failed", "user-create", "invitation-create", "invitation-use", "command"} <= kinds
    failed = [e for e in events if e["kind"] == "login-failed"]
    assert failed and failed[0]["data"] == {"username": TYPED_AT_LOGIN}
    used = next(e for e in events if e["kind"] == "invitation-use")
    assert used["data"]["address"] == GUEST_ADDRESS
    remote = next(e for e in events if e["kind"] == "command" and "gateway" in e["message"])
    assert remote["data"]["client"] == REMOTE_CLIENT and REMOTE_CLIENT in remote["message"]


@pytest.mark.parametrize("who", ["viewer1", "guest"])
def test_a_viewer_or_guest_reads_the_tests_events_without_addresses_or_logins(backend, who):
    events = _read(backend, who)
    assert events, "a viewer reads the commands"
    assert not [e for e in events if _shows_an_address(e)]
    assert TYPED_AT_LOGIN not in repr(events)
    assert not {"login", "login-failed", "logout", "user-create", "invitation-create", "invitation-use"} \
        & {e["kind"] for e in events}
    assert {e["kind"] for e in events} <= audit.VIEWER_KINDS | {
        e["kind"] for e in events if e["kind"].startswith(audit.VIEWER_KIND_PREFIXES)}
    remote = next(e for e in events if e["kind"] == "command" and "gateway" in e["message"])
    assert remote["message"] == f"gateway {audit.HIDDEN_ADDRESS} session s-1: step"
    assert remote["data"] == {"method": "step", "params": {}, "session": "s-1"}
    assert any(e["message"] == "operator1: cancel" for e in events)
    # asking for a kind it does not read gives nothing, and the paging counts what it reads
    assert _read(backend, who, kind="login-failed") == []
    assert _read(backend, who, kind="invitation-use") == []
    assert [e["id"] for e in _read(backend, who, offset=1, limit=1)] == [events[1]["id"]]


def test_an_operator_reads_more_but_no_failed_logins_and_no_addresses(backend):
    events = _read(backend, "operator1")
    kinds = {e["kind"] for e in events}
    assert {"login", "user-create", "invitation-create", "invitation-use", "command"} <= kinds
    assert "login-failed" not in kinds and TYPED_AT_LOGIN not in repr(events)
    assert not [e for e in events if _shows_an_address(e)]
    used = next(e for e in events if e["kind"] == "invitation-use")
    assert "address" not in used["data"] and used["data"]["invitation_id"] is not None
    assert _read(backend, "operator1", kind="login-failed") == []


def test_nobody_reads_the_log_without_a_session(backend):
    client, _tokens = backend
    assert client.get("/api/events").status_code == 401
