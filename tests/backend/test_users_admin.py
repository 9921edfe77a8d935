"""The admin's user management: the list the Users page shows, the last admin kept,
bounded inputs, and a disabled user's sessions ending at once, cached ones included."""

from __future__ import annotations

import pytest

from api_fixtures import running_app


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("users-admin") / "data") as api:
        yield api


def _account(api, username: str) -> dict:
    return next(u for u in api.get("/api/users").json() if u["username"] == username)


def test_the_list_gives_role_state_last_login_and_open_sessions(api):
    created = api.post("/api/users", json={"username": "list-user", "password": "list-password-1",
                                           "role": "operator"})
    assert created.status_code == 201, created.text
    never = _account(api, "list-user")
    assert (never["role"], never["disabled"], never["last_login"], never["open_sessions"]) == \
        ("operator", False, None, 0)
    api.login("list-user", "list-password-1")
    api.login("list-user", "list-password-1")
    seen = _account(api, "list-user")
    assert seen["last_login"] is not None and seen["open_sessions"] == 2
    assert all("password_hash" not in u for u in api.get("/api/users").json())
    for who in ("operator1", "viewer1"):                               # admin only
        assert api.get("/api/users", who).status_code == 403
        assert api.patch("/api/users/list-user", who, json={"role": "viewer"}).status_code == 403


def test_the_last_admin_can_be_neither_disabled_nor_demoted(api):
    for body in ({"disabled": True}, {"role": "operator"}, {"role": "viewer", "password": "another-password-1"}):
        refused = api.patch("/api/users/admin", json=body)
        assert refused.status_code == 409, refused.text
        assert "last enabled admin" in refused.json()["detail"]
    assert _account(api, "admin")["role"] == "admin" and not _account(api, "admin")["disabled"]
    assert api.get("/api/auth/me").status_code == 200                  # the admin's session lives on
    # with a second admin, the first may step down (and the second may not then)
    assert api.post("/api/users", json={"username": "second-admin", "password": "second-password-1",
                                        "role": "admin"}).status_code == 201
    assert api.patch("/api/users/second-admin", json={"role": "viewer"}).status_code == 200
    assert api.patch("/api/users/admin", json={"disabled": True}).status_code == 409


@pytest.mark.parametrize("body", [{"role": "root"}, {"password": "short"}, {"password": "p" * 2000},
                                  {"disabled": "yes please"}])
def test_a_bad_change_is_refused_and_changes_nothing(api, body):
    before = _account(api, "viewer1")
    refused = api.patch("/api/users/viewer1", json=body)
    assert refused.status_code == 422, refused.text
    assert _account(api, "viewer1") == before
    assert api.get("/api/auth/me", "viewer1").status_code == 200


def test_a_name_too_long_is_refused_before_any_lookup(api):
    assert api.patch("/api/users/" + "u" * 200, json={"role": "viewer"}).status_code == 422
    assert api.patch("/api/users/nobody-here", json={"role": "viewer"}).status_code == 404


def test_a_disabled_users_cached_session_ends_at_once(api):
    """The e-stop path and the websockets trust a cached session for up to 10 s; disabling
    the user (or a new password) must end it there too, not 10 s later."""
    assert api.post("/api/users", json={"username": "cached-user", "password": "cached-password-1",
                                        "role": "operator"}).status_code == 201
    cache = api.app.state.estop_path.sessions
    token = api.login("cached-user", "cached-password-1")
    assert cache.lookup(token).username == "cached-user"
    assert cache.cached(token)[1] is not None
    assert api.patch("/api/users/cached-user", json={"role": "viewer"}).status_code == 200
    assert cache.cached(token) == (False, None)                        # the new role is read again
    assert cache.lookup(token).role == "viewer"
    assert api.patch("/api/users/cached-user", json={"disabled": True}).status_code == 200
    assert cache.cached(token) == (True, None)                         # no session, at once
    assert api.http.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 401
    assert api.patch("/api/users/cached-user", json={"disabled": False}).status_code == 200
    token = api.login("cached-user", "cached-password-1")
    assert cache.lookup(token) is not None
    assert api.patch("/api/users/cached-user", json={"password": "cached-password-2"}).status_code == 200
    assert cache.cached(token) == (True, None)                         # a password reset: the same
    events = [e for e in api.get("/api/events?limit=200").json()
              if e["kind"] == "user-change" and (e["data"] or {}).get("username") == "cached-user"]
    assert {e["data"]["change"] for e in events} >= {"role", "disabled", "enabled", "password"}
