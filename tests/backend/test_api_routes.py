"""Every REST route of the backend, against the real app: worker and plant processes included.

One app per module (``create_app`` run by a TestClient, so its lifespan starts
the control worker and the simulated plant); the users are made through the
admin API. Tests do not depend on each other's order: each one takes control,
balances the box or closes runs as it needs (``Api.ready`` and friends).
"""

from __future__ import annotations

import csv
import io
import json
import time

import pytest
from fastapi.testclient import TestClient

from api_fixtures import ADMIN_PASSWORD, SHORT, running_app, wait_until
from backend.api.commands import COMMANDS
from backend.services.runs import IMPLICIT_RUN_NAME
from control_worker.limit_settings import LimitSettings

X_1MM = [0.001, 0.0, 0.0, 0.0, 0.0, 0.0]
HOME = [0.0] * 6
_POSE = [("Dx", "m"), ("Dy", "m"), ("Dz", "m"), ("Rx", "rad"), ("Ry", "rad"), ("Rz", "rad")]
CSV_HEADER = (["Time [s]", "Step", "Substep", "Correction Step"]
              + [f"Command {d} [{u}]" for d, u in _POSE] + [f"{d} [{u}]" for d, u in _POSE]
              + [f"{f} [N]" for f in ("Fx", "Fy", "Fz")] + [f"{m} [N·m]" for m in ("Mx", "My", "Mz")]
              + [f"{kind} {a} [{'N' if kind == 'Load Cell' else 'm'}]" for kind in ("Command", "LVDT", "Load Cell")
                 for a in ("X1", "X2", "Y1", "Z1", "Z2", "Z3")] + ["Worker Step"])


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("api-routes") / "data") as api:
        yield api


def _events(api, kind: str | None = None, **params) -> list[dict]:
    if kind is not None:
        params["kind"] = kind
    response = api.get("/api/events", params={"limit": 1000, **params})
    assert response.status_code == 200, response.text
    return response.json()


def _last_step_record(api, run_id: int) -> dict:
    document = api.get(f"/api/runs/{run_id}/export.json").json()
    assert document["steps"], f"run {run_id} has no steps"
    return document["steps"][-1]["record"]


# ---- health and auth --------------------------------------------------------------------------
def test_health_needs_no_login(api):
    response = api.get("/api/health", None)
    assert response.status_code == 200
    body = response.json()
    assert body["status"] == "ok"
    assert body["database"] == "ok"
    assert {key: body["worker"][key] for key in ("process", "connected", "restarts")} == \
        {"process": "running", "connected": True, "restarts": 0}
    assert body["gateway"]["port"] == api.settings.gateway_port


def test_login_ok_wrong_password_and_unknown_user(api):
    ok = api.http.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
    assert ok.status_code == 200
    body = ok.json()
    assert body["user"]["username"] == "admin" and body["user"]["role"] == "admin"
    assert len(body["token"]) >= 32 and body["expires_at"]
    assert ok.cookies.get("lbcb_session") == body["token"]          # the browser's session cookie
    # the cookie alone authenticates
    me = api.http.get("/api/auth/me")
    assert me.status_code == 200 and me.json()["username"] == "admin"
    api.http.cookies.clear()
    assert api.http.get("/api/auth/me").status_code == 401
    for credentials in ({"username": "admin", "password": "not-the-password"},
                        {"username": "nobody-here", "password": ADMIN_PASSWORD}):
        wrong = api.http.post("/api/auth/login", json=credentials)
        assert wrong.status_code == 401, credentials
        assert wrong.json()["detail"] == "wrong username or password"
        assert "lbcb_session" not in wrong.cookies
    assert api.http.post("/api/auth/login", json={"username": "admin"}).status_code == 422
    api.http.cookies.clear()
    failed = _events(api, "login-failed")
    assert {e["data"]["username"] for e in failed} >= {"admin", "nobody-here"}


def test_me_names_the_token_owner(api):
    for who, role in (("admin", "admin"), ("operator1", "operator"), ("viewer1", "viewer")):
        response = api.get("/api/auth/me", who)
        assert response.status_code == 200
        assert response.json()["username"] == who and response.json()["role"] == role
        assert "password_hash" not in response.json()
    assert api.get("/api/auth/me", None).status_code == 401
    bogus = api.http.get("/api/auth/me", headers={"Authorization": "Bearer not-a-token"})
    assert bogus.status_code == 401
    assert bogus.headers["www-authenticate"] == "Bearer"


def test_logout_invalidates_the_token(api):
    token = api.login("operator1")
    headers = {"Authorization": f"Bearer {token}"}
    assert api.http.get("/api/auth/me", headers=headers).status_code == 200
    response = api.http.post("/api/auth/logout", headers=headers)
    assert response.status_code == 200 and response.json() == {"logged_out": True}
    assert api.http.get("/api/auth/me", headers=headers).status_code == 401
    assert api.http.post("/api/auth/logout", headers=headers).status_code == 401
    # the other session of the same user lives on
    assert api.get("/api/auth/me", "operator1").status_code == 200
    assert any(e["message"] == "operator1 logged out" for e in _events(api, "logout"))


# ---- users ---------------------------------------------------------------------------------------
def test_users_list_create_patch_admin_only(api):
    listed = api.get("/api/users")
    assert listed.status_code == 200
    assert {"admin", "operator1", "operator2", "viewer1"} <= {u["username"] for u in listed.json()}
    assert all("password_hash" not in u for u in listed.json())

    created = api.post("/api/users", json={"username": "route-user", "password": "route-password-1"})
    assert created.status_code == 201, created.text
    assert created.json()["role"] == "viewer" and created.json()["disabled"] is False
    token = api.login("route-user", "route-password-1")
    assert api.http.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 200

    promoted = api.patch("/api/users/route-user", json={"role": "operator"})
    assert promoted.status_code == 200 and promoted.json()["role"] == "operator"
    changed = api.patch("/api/users/route-user", json={"password": "route-password-2"})
    assert changed.status_code == 200
    # a password change ends the user's sessions; the new password works, the old one not
    assert api.http.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 401
    assert api.http.post("/api/auth/login", json={"username": "route-user",
                                                  "password": "route-password-1"}).status_code == 401
    token = api.login("route-user", "route-password-2")
    disabled = api.patch("/api/users/route-user", json={"disabled": True})
    assert disabled.status_code == 200 and disabled.json()["disabled"] is True
    assert api.http.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 401
    assert api.http.post("/api/auth/login", json={"username": "route-user",
                                                  "password": "route-password-2"}).status_code == 401
    api.http.cookies.clear()
    assert api.patch("/api/users/route-user", json={"disabled": False}).json()["disabled"] is False

    kinds = [(e["data"] or {}).get("change") for e in _events(api, "user-change")
             if (e["data"] or {}).get("username") == "route-user"]
    assert {"role", "password", "disabled", "enabled"} <= set(kinds)
    assert any(e["data"]["username"] == "route-user" for e in _events(api, "user-create"))


@pytest.mark.parametrize("body", [
    {"username": "x", "password": "long-enough-password"},                  # name too short
    {"username": "Upper-Case", "password": "long-enough-password"},         # not a-z0-9_.-
    {"username": "short-pass", "password": "short"},                        # password < 10
    {"username": "bad-role", "password": "long-enough-password", "role": "root"},
    {"username": "operator1", "password": "long-enough-password"},          # taken
    {"password": "long-enough-password"},                                   # no username
])
def test_user_create_validation_is_422(api, body):
    before = {u["username"] for u in api.get("/api/users").json()}
    response = api.post("/api/users", json=body)
    assert response.status_code == 422, response.text
    assert {u["username"] for u in api.get("/api/users").json()} == before


def test_user_patch_refusals(api):
    assert api.patch("/api/users/nobody-at-all", json={"role": "viewer"}).status_code == 404
    assert api.patch("/api/users/viewer1", json={"password": "short"}).status_code == 422
    assert api.patch("/api/users/viewer1", json={"role": "root"}).status_code == 422
    # the last enabled admin can be neither demoted nor disabled
    demote = api.patch("/api/users/admin", json={"role": "operator"})
    assert demote.status_code == 409, demote.text
    assert api.patch("/api/users/admin", json={"disabled": True}).status_code == 409
    assert api.get("/api/auth/me").json()["role"] == "admin"
    # not for operators or viewers
    for who in ("operator1", "viewer1"):
        assert api.get("/api/users", who).status_code == 403
        assert api.post("/api/users", who, json={"username": "sneaky", "password": "sneaky-password"}
                        ).status_code == 403
        assert api.patch("/api/users/viewer1", who, json={"role": "admin"}).status_code == 403
    assert api.get("/api/auth/me", "viewer1").json()["role"] == "viewer"
    assert "sneaky" not in {u["username"] for u in api.get("/api/users").json()}


# ---- control ------------------------------------------------------------------------------------
def test_control_claim_release_conflict_and_admin_takeover(api):
    api.nobody_in_control()
    assert api.get("/api/control", "viewer1").json()["holder"] == None
    assert api.post("/api/control/claim", "viewer1").status_code == 403
    claimed = api.post("/api/control/claim", "operator1")
    assert claimed.status_code == 200 and claimed.json() == {"holder": "operator1"}
    assert api.post("/api/control/claim", "operator1").status_code == 200        # idempotent
    other = api.post("/api/control/claim", "operator2")
    assert other.status_code == 409 and "operator1 holds control" in other.json()["detail"]
    assert api.post("/api/control/claim", "operator2",
                    params={"force": "true", "reason": "test set-up"}).status_code == 403
    assert api.post("/api/control/release", "operator2").status_code == 409
    assert api.get("/api/control").json()["holder"] == "operator1"
    # an admin takes over (audited), then gives it back
    taken = api.post("/api/control/claim", "admin", params={"force": "true", "reason": "test set-up"})
    assert taken.status_code == 200 and taken.json() == {"holder": "admin"}
    assert api.get("/api/control", "operator1").json()["holder"] == "admin"
    assert api.post("/api/control/release", "operator1").status_code == 409
    released = api.post("/api/control/release", "admin")
    assert released.status_code == 200 and released.json() == {"holder": None}
    takeover = _events(api, "control-takeover")
    assert takeover and takeover[0]["data"]["previous"] == "operator1"
    assert takeover[0]["data"]["reason"] == "test set-up"
    assert any(e["message"] == "operator1 took control" for e in _events(api, "control-claim"))
    assert any(e["message"] == "admin released control" for e in _events(api, "control-release"))


def test_demoting_or_disabling_the_holder_releases_control(api):
    api.nobody_in_control()
    assert api.post("/api/users", json={"username": "lease-holder", "password": "lease-password-1",
                                        "role": "operator"}).status_code == 201
    headers = {"Authorization": f"Bearer {api.login('lease-holder', 'lease-password-1')}"}
    assert api.http.post("/api/control/claim", headers=headers).status_code == 200
    assert api.patch("/api/users/lease-holder", json={"role": "viewer"}).status_code == 200
    assert api.get("/api/control").json()["holder"] == None
    assert api.post("/api/control/claim", "operator1").status_code == 200       # nobody is locked out
    api.nobody_in_control()
    # the same for a disabled account
    assert api.patch("/api/users/lease-holder", json={"role": "operator"}).status_code == 200
    headers = {"Authorization": f"Bearer {api.login('lease-holder', 'lease-password-1')}"}
    assert api.http.post("/api/control/claim", headers=headers).status_code == 200
    assert api.patch("/api/users/lease-holder", json={"disabled": True}).status_code == 200
    assert api.get("/api/control").json()["holder"] == None
    released = [e for e in _events(api, "control-release") if (e["data"] or {}).get("username") == "lease-holder"]
    assert [e["data"]["reason"] for e in released] == ["account disabled", "role changed to viewer"]
    # a promotion or an operator's other changes leave a lease alone
    api.give_control("operator1")
    assert api.patch("/api/users/operator1", json={"role": "operator"}).status_code == 200
    assert api.get("/api/control").json()["holder"] == "operator1"
    api.nobody_in_control()


def test_control_of_a_holder_whose_sessions_ended_can_be_claimed(api):
    api.nobody_in_control()
    token = api.login("operator2")
    headers = {"Authorization": f"Bearer {token}"}
    assert api.http.post("/api/control/claim", headers=headers).status_code == 200
    assert api.post("/api/control/claim", "operator1").status_code == 409
    # operator2's sessions end: theirs and the fixture's
    assert api.http.post("/api/auth/logout", headers=headers).status_code == 200
    assert api.post("/api/auth/logout", "operator2").status_code == 200
    try:
        claimed = api.post("/api/control/claim", "operator1")
        assert claimed.status_code == 200, claimed.text
        assert api.get("/api/control").json()["holder"] == "operator1"
    finally:
        api.tokens["operator2"] = api.login("operator2")
        api.nobody_in_control()


# ---- settings -------------------------------------------------------------------------------------
def test_settings_get_and_schema(api):
    settings = api.get("/api/settings", "viewer1")
    assert settings.status_code == 200
    document = settings.json()
    assert {"hardware", "control_point_m", "ramp_hold", "mixed_mode", "auto_balance",
            "heartbeat_timeout_s"} <= set(document)
    assert document["hardware"]["preset"] == "fifth-scale-left"
    on_disk = json.loads(api.settings.worker_config_path.read_text())
    assert on_disk == document
    schema = api.get("/api/settings/schema", "viewer1")
    assert schema.status_code == 200
    assert set(schema.json()["properties"]) == set(document)
    assert schema.json()["additionalProperties"] is False


def test_settings_put_is_loaded_into_the_worker(api):
    original = api.get("/api/settings").json()
    api.ready("operator1")
    try:
        durations = {}
        for ramp, hold in ((0.5, 0.3), (2.0, 1.0)):
            document = {**original, "ramp_hold": {**original["ramp_hold"], "ramp_time_s": ramp,
                                                  "hold_time_s": hold}}
            response = api.put("/api/settings", "operator1", json=document)
            assert response.status_code == 200, response.text
            assert response.json()["ramp_hold"]["ramp_time_s"] == ramp
            assert api.get("/api/settings", "viewer1").json()["ramp_hold"]["hold_time_s"] == hold
            assert json.loads(api.settings.worker_config_path.read_text())["ramp_hold"]["ramp_time_s"] == ramp
            # the worker uses it: a step without settings of its own ramps and holds this long
            api.step(X_1MM if ramp < 1 else HOME, "operator1", settings=None)
            record = _last_step_record(api, api.open_run()["id"])
            durations[ramp] = record["duration_s"]
            assert ramp + hold <= record["duration_s"] < ramp + hold + 2.5, record["duration_s"]
        assert durations[2.0] > durations[0.5] + 1.5
        changes = _events(api, "setting-change")
        assert changes[0]["message"] == "operator1 loaded settings: ramp_hold.hold_time_s, ramp_hold.ramp_time_s"
        assert changes[0]["data"]["keys"] == ["ramp_hold.hold_time_s", "ramp_hold.ramp_time_s"]
    finally:
        api.give_control("admin")
        assert api.put("/api/settings", json=original).status_code == 200
        api.close_runs()


@pytest.mark.parametrize("change, status", [
    ({"ramp_hold": {"ramp_time_s": -1.0}}, 422),                   # fails validation
    ({"no_such_setting": 1}, 422),                                 # unknown key
    ({"ramp_hold": {"tolerance_m": [0.0] * 6}}, 422),                       # a field validator's refusal
    ({"heartbeat_timeout_s": 0.2}, 422),                           # below the watchdog's floor
    ({"heartbeat_timeout_s": 5.0}, 403),                           # the watchdog: admins only
    ({"hardware": {"preset": "full-scale-left"}}, 403),            # another box's limits: admins only
])
def test_settings_put_refused_changes_nothing(api, change, status):
    original = api.get("/api/settings").json()
    on_disk = api.settings.worker_config_path.read_text()
    changes_before = len(_events(api, "setting-change"))
    api.give_control("operator1")
    document = json.loads(json.dumps(original))
    for key, value in change.items():
        document[key] = {**document[key], **value} if isinstance(value, dict) and key in document else value
    response = api.put("/api/settings", "operator1", json=document)
    assert response.status_code == status, response.text
    assert api.get("/api/settings").json() == original
    assert api.settings.worker_config_path.read_text() == on_disk
    assert len(_events(api, "setting-change")) == changes_before
    # without control, even a valid document is refused
    api.give_control("admin")
    assert api.put("/api/settings", "operator1", json=original).status_code == 409
    assert api.put("/api/settings", "viewer1", json=original).status_code == 403


# ---- configurations -------------------------------------------------------------------------------
def test_configurations_save_list_get_versions(api):
    base = api.get("/api/settings").json()
    first = api.post("/api/configurations", "operator1",
                     json={"name": "rc-pier", "document": base, "comment": "defaults"})
    assert first.status_code == 201, first.text
    assert first.json()["version"] == 1 and first.json()["comment"] == "defaults"
    tighter = {**base, "ramp_hold": {**base["ramp_hold"], "ramp_time_s": 1.5}}
    second = api.post("/api/configurations", "operator1", json={"name": "rc-pier", "document": tighter})
    assert second.status_code == 201 and second.json()["version"] == 2
    # a partial document is completed with the defaults before it is stored
    partial = api.post("/api/configurations", "operator2",
                       json={"name": "partial", "document": {"heartbeat_timeout_s": 3.0}})
    assert partial.status_code == 201
    assert partial.json()["document"]["heartbeat_timeout_s"] == 3.0
    assert partial.json()["document"]["ramp_hold"] == base["ramp_hold"]

    listed = {c["name"]: c for c in api.get("/api/configurations", "viewer1").json()}
    assert listed["rc-pier"]["version"] == 2 and listed["partial"]["version"] == 1
    latest = api.get("/api/configurations/rc-pier", "viewer1").json()
    assert latest["version"] == 2 and latest["document"]["ramp_hold"]["ramp_time_s"] == 1.5
    v1 = api.get("/api/configurations/rc-pier", "viewer1", params={"version": 1}).json()
    assert v1["version"] == 1 and v1["document"] == base
    versions = api.get("/api/configurations/rc-pier/versions", "viewer1").json()
    assert [v["version"] for v in versions] == [1, 2]
    saves = [e["data"] for e in _events(api, "configuration-save")]
    assert {"name": "rc-pier", "version": 2} in saves


def test_configurations_export_import_round_trip(api):
    base = api.get("/api/settings").json()
    document = {**base, "heartbeat_timeout_s": 4.0}
    saved = api.post("/api/configurations", "operator1",
                     json={"name": "exchange", "document": document, "comment": "to share"}).json()
    exported = api.get("/api/configurations/exchange/export", "viewer1")
    assert exported.status_code == 200
    exchange = exported.json()
    assert exchange["name"] == "exchange" and exchange["version"] == saved["version"]
    assert exchange["document"] == document and exchange["comment"] == "to share"
    # back in under the same name: the next version; under a new name: version 1
    again = api.post("/api/configurations/import", "operator1", json=exchange)
    assert again.status_code == 201, again.text
    assert again.json()["version"] == saved["version"] + 1 and again.json()["document"] == document
    renamed = api.post("/api/configurations/import", "operator1", json={**exchange, "name": "exchange-copy"})
    assert renamed.status_code == 201 and renamed.json()["version"] == 1
    round_trip = api.get("/api/configurations/exchange-copy/export").json()
    assert round_trip["document"] == exchange["document"] and round_trip["comment"] == exchange["comment"]
    # bad exchange files
    assert api.post("/api/configurations/import", "operator1",
                    json={**exchange, "document": {"bogus": 1}}).status_code == 422
    assert api.post("/api/configurations/import", "operator1", json={"document": document}).status_code == 422
    assert api.post("/api/configurations/import", "operator1",
                    json={**exchange, "comment": 5}).status_code == 422
    assert api.post("/api/configurations/import", "viewer1", json=exchange).status_code == 403
    assert [v["version"] for v in api.get("/api/configurations/exchange/versions").json()] == \
        [saved["version"], saved["version"] + 1]


def test_configuration_load_into_the_worker(api):
    base = api.get("/api/settings").json()
    fast = {**base, "ramp_hold": {**base["ramp_hold"], "ramp_time_s": 0.6, "hold_time_s": 0.2}}
    saved = api.post("/api/configurations", "operator1", json={"name": "fast-steps", "document": fast}).json()
    other_box = {**base, "hardware": {**base["hardware"], "preset": "full-scale-left"}}
    api.post("/api/configurations", "operator1", json={"name": "other-box", "document": other_box})
    api.ready("operator1")
    try:
        loaded = api.post("/api/configurations/fast-steps/load", "operator1")
        assert loaded.status_code == 200, loaded.text
        assert loaded.json() == fast
        assert api.get("/api/settings").json() == fast
        event = _events(api, "setting-change")[0]
        assert event["data"] == {"source": f"configuration fast-steps v{saved['version']}",
                                 "keys": ["ramp_hold.hold_time_s", "ramp_hold.ramp_time_s"]}
        assert event["message"] == (f"operator1 loaded configuration fast-steps v{saved['version']}: "
                                    "ramp_hold.hold_time_s, ramp_hold.ramp_time_s")
        api.step(X_1MM, "operator1", settings=None)
        record = _last_step_record(api, api.open_run()["id"])
        assert 0.8 <= record["duration_s"] < 2.3, record["duration_s"]
        # a different box has other limits: an admin's change, and then the worker
        # refuses it (it needs a restart); nothing changes
        refused = api.post("/api/configurations/other-box/load", "operator1")
        assert refused.status_code == 403 and "limits" in refused.json()["detail"], refused.text
        api.give_control("admin")
        refused = api.post("/api/configurations/other-box/load", "admin")
        assert refused.status_code == 409, refused.text
        assert api.get("/api/settings").json() == fast
        api.give_control("operator1")
        assert api.post("/api/configurations/fast-steps/load", "operator2").status_code == 409
        assert api.post("/api/configurations/fast-steps/load", "viewer1").status_code == 403
    finally:
        api.give_control("admin")
        assert api.put("/api/settings", json=base).status_code == 200
        api.step(HOME)
        api.close_runs()


def test_limits_the_present_pose_violates_are_refused_by_the_worker(api):
    original = api.get("/api/settings").json()
    limits = LimitSettings.for_preset(original["hardware"]["preset"]).model_dump(mode="json")
    limits["displacement"]["upper"][0] = 0.5e-3                     # x at most 0.5 mm
    tight = {**original, "limits": limits}
    api.ready("operator1")
    try:
        api.step(X_1MM, "operator1")
        refused = api.put("/api/settings", "operator1", json=tight)
        assert refused.status_code == 403, refused.text              # limits: an admin's change
        api.give_control("admin")
        refused = api.put("/api/settings", json=tight)
        assert refused.status_code == 409, refused.text              # x is at 1 mm now
        assert "limits-violated" in refused.json()["detail"]
        assert api.get("/api/settings").json() == original
        api.step(HOME)
        loaded = api.put("/api/settings", json=tight)                # at home they hold
        assert loaded.status_code == 200, loaded.text
        assert _events(api, "limits-change")[0]["data"]["changes"]["limits"]["to"] == limits
    finally:
        api.give_control("admin")
        assert api.put("/api/settings", json=original).status_code == 200
        api.close_runs()


def test_configuration_refused_by_a_field_validator_is_422(api):
    document = {"ramp_hold": {"tolerance_m": [0.0] * 6}}
    response = api.post("/api/configurations", "operator1", json={"name": "zero-tolerance", "document": document})
    assert response.status_code == 422


def test_configuration_not_found_and_invalid(api):
    api.give_control("operator1")
    for path in ("/api/configurations/no-such", "/api/configurations/no-such/versions",
                 "/api/configurations/no-such/export"):
        assert api.get(path, "viewer1").status_code == 404, path
    api.post("/api/configurations", "operator1", json={"name": "only-one", "document": {}})
    assert api.get("/api/configurations/only-one", params={"version": 99}).status_code == 404
    assert api.get("/api/configurations/only-one/export", params={"version": 99}).status_code == 404
    assert api.post("/api/configurations/no-such/load", "operator1").status_code == 404
    assert api.post("/api/configurations/only-one/load", "operator1", params={"version": 99}).status_code == 404
    for body in ({"name": "bad-doc", "document": {"ramp_hold": {"ramp_time_s": 0}}},
                 {"name": " spaced ", "document": {}},
                 {"name": "", "document": {}},
                 {"name": "no-doc"}):
        assert api.post("/api/configurations", "operator1", json=body).status_code == 422, body
    assert "bad-doc" not in {c["name"] for c in api.get("/api/configurations").json()}
    assert api.post("/api/configurations", "viewer1", json={"name": "v", "document": {}}).status_code == 403
    api.nobody_in_control()


# ---- runs ------------------------------------------------------------------------------------------
def test_run_lifecycle_steps_samples_and_exports(api):
    api.close_runs()
    api.ready("operator1")
    started = api.post("/api/runs", "operator1", json={"specimen_name": "pier-7", "specimen_notes": "f'c 35 MPa"})
    assert started.status_code == 201, started.text
    run = started.json()
    assert run["stopped_at"] is None and run["specimen_name"] == "pier-7"
    assert run["operator_id"] == next(u["id"] for u in api.get("/api/users").json() if u["username"] == "operator1")
    try:
        again = api.post("/api/runs", "operator2", json={"specimen_name": "second"})
        assert again.status_code == 409, again.text
        assert api.post("/api/runs", "viewer1", json={}).status_code == 403
        assert [r["id"] for r in api.get("/api/runs", "viewer1").json() if r["stopped_at"] is None] == [run["id"]]
        assert api.get(f"/api/runs/{run['id']}", "viewer1").json() == run

        for target in (X_1MM, HOME, X_1MM):
            api.step(target, "operator1")
        page = api.get(f"/api/runs/{run['id']}/steps", "viewer1").json()
        assert page["total"] == 3 and len(page["items"]) == 3
        assert [s["target"][0] for s in page["items"]] == pytest.approx([0.001, 0.0, 0.001])
        assert all(s["converged"] and s["kind"] == "step" for s in page["items"])
        assert abs(page["items"][0]["measured_cartesian"][0] - 0.001) < 1e-4
        second = api.get(f"/api/runs/{run['id']}/steps", params={"offset": 1, "limit": 1}).json()
        assert second["total"] == 3 and second["offset"] == 1 and second["limit"] == 1
        assert [s["id"] for s in second["items"]] == [page["items"][1]["id"]]
        assert api.get(f"/api/runs/{run['id']}/steps", params={"offset": 5}).json()["items"] == []
        assert api.get(f"/api/runs/{run['id']}/steps", params={"limit": 0}).status_code == 422
        assert api.get(f"/api/runs/{run['id']}/steps", params={"offset": -1}).status_code == 422
        # the run's event log holds the commands sent while it was open
        in_run = _events(api, "command", run_id=run["id"])
        assert [e["data"]["method"] for e in in_run].count("step") == 3
        assert all(e["run_id"] == run["id"] for e in in_run)

        # the archive filled while the run was open (one chunk a second, 100 rows/s)
        samples = wait_until(lambda: (s := api.get(f"/api/runs/{run['id']}/samples",
                                                   params={"max_points": 100_000}).json())["rows"]
                             and len(s["rows"]) > 300 and s, 10.0, message="archived samples")
        columns = samples["columns"]
        assert columns[0] == "time" and {"phase", "stroke.X1", "force.Z3", "measured_displacement.x",
                                         "measured_load.Fz"} <= set(columns)
        assert samples["decimation"] == "none"
        times = [row[0] for row in samples["rows"]]
        assert times == sorted(times)
        assert 60 < len(times) / (times[-1] - times[0]) < 130       # archive_rate_hz = 100
        x = [row[columns.index("measured_displacement.x")] for row in samples["rows"]]
        assert max(x) - min(x) > 0.0008                              # the 1 mm steps are in it
        # the archive grows meanwhile: ask for the same span
        span = {"t_from": times[0], "t_to": times[-1]}
        envelope = api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 10, **span}).json()
        assert 0 < len(envelope["rows"]) <= 10 and envelope["decimation"] == "minmax"
        assert max(r[columns.index("measured_displacement.x")] for r in envelope["rows"]) == pytest.approx(max(x))
        strided = api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 10, "method": "stride"}).json()
        assert 0 < len(strided["rows"]) <= 10 and strided["decimation"] == "stride"
        window = api.get(f"/api/runs/{run['id']}/samples",
                         params={"t_from": times[10], "t_to": times[20], "max_points": 1000}).json()
        assert [r[0] for r in window["rows"]] == pytest.approx(times[10:21], abs=1e-5)
        for bad in ({"method": "mean"}, {"max_points": 1}, {"t_from": 5.0, "t_to": 1.0}):
            assert api.get(f"/api/runs/{run['id']}/samples", params=bad).status_code == 422, bad

        exported = api.get(f"/api/runs/{run['id']}/export.csv", "viewer1")
        assert exported.status_code == 200
        assert exported.headers["content-type"].startswith("text/csv")
        assert f'filename="run-{run["id"]}.csv"' in exported.headers["content-disposition"]
        rows = list(csv.reader(io.StringIO(exported.text)))
        assert rows[0] == CSV_HEADER
        assert len(rows) == 4 and [int(r[1]) for r in rows[1:]] == [s["step"] for s in page["items"]] == [1, 2, 3]
        assert float(rows[1][CSV_HEADER.index("Command Dx [m]")]) == pytest.approx(0.001)
        assert float(rows[1][CSV_HEADER.index("Dx [m]")]) == pytest.approx(0.001, abs=1e-4)
        as_json = api.get(f"/api/runs/{run['id']}/export.json", "viewer1")
        assert as_json.status_code == 200 and as_json.headers["content-type"] == "application/json"
        document = as_json.json()
        assert document["run"]["id"] == run["id"] and document["run"]["operator"] == "operator1"
        assert document["run"]["specimen_notes"] == "f'c 35 MPa"
        assert document["run"]["configuration"] == api.get("/api/settings").json()
        assert [s["record"]["target"][0] for s in document["steps"]] == pytest.approx([0.001, 0.0, 0.001])
        seqs = [s["seq"] for s in document["steps"]]
        assert seqs == sorted(seqs) and len(set(seqs)) == 3
    finally:
        # only the holder of control stops the run
        refused = api.post("/api/runs/stop", "operator2", json={"exit_status": "aborted"})
        stopped = api.post("/api/runs/stop", "operator1", json={"exit_status": "aborted", "reason": "done here"})
    assert refused.status_code == 409 and "does not hold control" in refused.json()["detail"], refused.text
    assert stopped.status_code == 200, stopped.text
    assert stopped.json()["exit_status"] == "aborted" and stopped.json()["reason"] == "done here"
    assert stopped.json()["stopped_at"] is not None
    assert api.post("/api/runs/stop", "operator1", json={}).status_code == 409            # no run open
    assert api.post("/api/runs/stop", "operator1", json={"exit_status": "interrupted"}).status_code == 422
    # a stopped run's archive no longer grows
    count = len(api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 100_000}).json()["rows"])
    time.sleep(2.2)
    assert len(api.get(f"/api/runs/{run['id']}/samples", params={"max_points": 100_000}).json()["rows"]) == count
    events = _events(api, run_id=run["id"])
    assert {"run-start", "run-stop"} <= {e["kind"] for e in events}


def test_run_from_a_saved_configuration_and_not_found(api):
    api.close_runs()
    api.give_control("operator1")
    base = api.get("/api/settings").json()
    saved = api.post("/api/configurations", "operator1",
                     json={"name": "run-config", "document": {**base, "heartbeat_timeout_s": 2.5}}).json()
    missing = api.post("/api/runs", "operator1", json={"configuration_name": "no-such-config"})
    assert missing.status_code == 404
    assert api.post("/api/runs", "operator1", json={"configuration_name": "run-config",
                                                    "configuration_version": 9}).status_code == 404
    assert api.open_run() is None
    assert api.post("/api/runs", "operator1", json={"specimen_name": "n" * 201}).status_code == 422
    assert api.open_run() is None
    run = api.post("/api/runs", "operator1", json={"configuration_name": "run-config"}).json()
    try:
        assert run["configuration_id"] == saved["id"]
        snapshot = api.get(f"/api/runs/{run['id']}/export.json").json()["run"]["configuration"]
        assert snapshot == saved["document"]
    finally:
        api.close_runs()
    for path in ("", "/steps", "/samples", "/export.csv", "/export.json"):
        assert api.get(f"/api/runs/999999{path}", "viewer1").status_code == 404, path
    assert api.get("/api/runs", params={"limit": 0}).status_code == 422


def test_steps_outside_a_run_go_into_an_implicit_run(api):
    api.close_runs()
    api.ready("operator1")
    api.step(X_1MM, "operator1")
    implicit = api.open_run()
    assert implicit is not None and implicit["specimen_name"] == IMPLICIT_RUN_NAME
    assert api.get(f"/api/runs/{implicit['id']}/steps").json()["total"] == 1
    explicit = api.post("/api/runs", "operator1", json={"specimen_name": "explicit"})
    assert explicit.status_code == 201, explicit.text     # the implicit run does not block a real one
    closed = api.get(f"/api/runs/{implicit['id']}").json()
    assert closed["stopped_at"] is not None and closed["exit_status"] == "success"
    api.step(HOME, "operator1")
    assert api.get(f"/api/runs/{explicit.json()['id']}/steps").json()["total"] == 1
    assert api.get(f"/api/runs/{implicit['id']}/steps").json()["total"] == 1
    api.close_runs()


def test_a_refused_run_start_leaves_the_implicit_run_open(api):
    api.close_runs()
    api.ready("operator1")
    api.step(X_1MM, "operator1")
    implicit = api.open_run()
    assert implicit is not None and implicit["specimen_name"] == IMPLICIT_RUN_NAME
    try:
        assert api.post("/api/runs", "operator1", json={"specimen_name": "n" * 201}).status_code == 422
        assert api.get(f"/api/runs/{implicit['id']}").json()["stopped_at"] is None
    finally:
        api.step(HOME, "operator1")
        api.close_runs()


# ---- events -------------------------------------------------------------------------------------------
def test_events_list_and_filters(api):
    api.give_control("operator1")           # a claim, then a command and a setting change
    api.command("status", "operator1")
    api.command("cancel", "operator1")
    settings = api.get("/api/settings").json()
    assert api.put("/api/settings", "operator1", json=settings).status_code == 200
    every = _events(api)
    assert every == sorted(every, key=lambda e: (e["time"], e["id"]), reverse=True)       # newest first
    kinds = {e["kind"] for e in every}
    assert {"login", "control-claim", "setting-change", "command", "user-create"} <= kinds
    for kind in ("login", "control-claim", "setting-change", "command"):
        only = _events(api, kind)
        assert only and {e["kind"] for e in only} == {kind}
    commands = _events(api, "command")
    assert commands[0]["message"] == "operator1: cancel" and commands[0]["data"]["method"] == "cancel"
    assert all(e["data"]["method"] != "status" for e in commands)            # reads are not audited
    users = {u["username"]: u["id"] for u in api.get("/api/users").json()}
    assert commands[0]["user_id"] == users["operator1"]
    paged = api.get("/api/events", params={"offset": 1, "limit": 2}).json()
    assert [e["id"] for e in paged] == [e["id"] for e in every[1:3]]
    read_by_viewer = api.get("/api/events", "viewer1", params={"limit": 1000}).json()     # pages after the role's choice
    paged = api.get("/api/events", "viewer1", params={"offset": 1, "limit": 2}).json()
    assert [e["id"] for e in paged] == [e["id"] for e in read_by_viewer[1:3]]
    since = api.get("/api/events", params={"since": commands[0]["time"], "limit": 1000}).json()
    assert commands[0]["id"] in {e["id"] for e in since} and len(since) < len(every)
    assert _events(api, "no-such-kind") == []
    assert api.get("/api/events", params={"limit": 0}).status_code == 422
    assert api.get("/api/events", params={"since": "yesterday"}).status_code == 422
    assert api.get("/api/events", None).status_code == 401


def test_a_cancel_names_the_operator_who_sent_it_not_what_the_client_wrote(api):
    # The worker logs "cancelled by <by>" and the archive ends an activity with it: an operator's
    # client cannot pass a remote session (or anybody else) off as the one who held the box.
    api.give_control("operator1")
    assert api.command("cancel", "operator1", by="remote session 7", reason="idle timeout").status_code == 200
    sent = _events(api, "command")[0]
    assert sent["data"]["method"] == "cancel"
    assert sent["data"]["params"] == {"by": "operator operator1", "reason": "idle timeout"}


# ---- commands -----------------------------------------------------------------------------------------
def test_commands_status_balance_pressure_step(api):
    api.close_runs()
    api.give_control("operator1")
    status = api.command("status", "viewer1").json()["result"]
    assert {"phase", "pressure", "balanced", "fault", "journal", "timing"} <= set(status)
    if status["phase"] != "idle" or status["fault"]:
        api.ready("operator1")
    api.command("pressure", "operator1", state="off")             # also clears the balance
    assert api.status()["balanced"] is False
    refused = api.command("pressure", "operator1", expect=409, state="high")
    assert "auto-balance" in refused.json()["detail"]
    assert api.status()["pressure"] == "off"
    assert api.command("auto_balance", "operator1").json()["result"]["phase"] == "balancing"
    api.wait_status(lambda s: s["phase"] == "idle" and s["balanced"], 30.0, "auto-balance")
    assert api.command("pressure", "operator1", state="low").json() == {"result": {"pressure": "low"}}
    assert api.command("pressure", "operator1", state="high").json() == {"result": {"pressure": "high"}}
    before = api.status()
    started = api.command("step", "operator1", target=X_1MM, settings=SHORT).json()["result"]
    assert started["started"] == "step" and started["phase"] == "ramp"
    assert started["time"] >= before["time"] and started["interruptions"] == before["interruptions"]
    busy = api.command("step", "operator1", expect=409, target=HOME, settings=SHORT)
    assert "busy" in busy.json()["detail"]
    after = api.wait_status(lambda s: s["phase"] == "idle" and s["steps"] > before["steps"], 15.0, "the step")
    assert after["target_pose"][0] == pytest.approx(0.001)
    api.wait_status(lambda s: s["journal"]["last_seq"] > before["journal"]["last_seq"]
                    and s["journal"]["acked_seq"] == s["journal"]["last_seq"], 10.0, "the step to be stored")
    run = api.open_run()
    steps = api.get(f"/api/runs/{run['id']}/steps").json()["items"]
    assert steps[-1]["target"][0] == pytest.approx(0.001)
    api.step(HOME, "operator1")
    api.close_runs()


@pytest.mark.parametrize("method, params", [
    ("pressure", {"state": "very-high"}),          # not a pressure
    ("step", {"target": [0.0] * 5}),               # five numbers are not a pose
    ("jog", {"actuator": "Q9", "delta_m": 0.001}),  # no such actuator
    ("pressure", {"state": "off", "extra": 1}),    # unknown parameter
])
def test_commands_with_bad_params_are_refused_by_the_worker(api, method, params):
    api.give_control("operator1")
    before = api.status()
    response = api.command(method, "operator1", expect=None, **params)
    # malformed parameters are 422 over REST (-32602 over JSON-RPC), and change nothing
    assert response.status_code == 422, response.text
    after = api.status()
    assert (after["phase"], after["pressure"], after["steps"]) == (before["phase"], before["pressure"],
                                                                   before["steps"])


def test_unknown_and_internal_worker_methods_are_not_commands(api):
    api.give_control("admin")
    internal = {"shutdown", "load_config", "ack", "heartbeat", "ping"}     # the backend's own worker methods
    assert not internal & set(COMMANDS), "a worker-internal method became an API command"
    for method in ("no_such_command", *sorted(internal)):
        response = api.command(method, expect=None)
        assert response.status_code == 404, (method, response.text)
        assert "unknown command" in response.json()["detail"]
    assert api.get("/api/health").json()["worker"]["connected"] is True
    assert api.post("/api/commands/status").status_code == 200          # no body: no params
    not_an_object = api.post("/api/commands/status", json=[1, 2])
    assert not_an_object.status_code == 422


def test_a_param_named_method_is_refused_cleanly(api):
    lenient = TestClient(api.app, raise_server_exceptions=False)      # the same app, as a client sees it
    api.give_control("admin")
    response = lenient.post("/api/commands/status", headers=api.h("admin"), json={"method": "x"})
    assert response.status_code in (409, 422), response.status_code


def test_a_command_that_reached_the_worker_is_audited(api):
    api.give_control("admin")
    api.command("pressure", state="off")                           # clears the balance
    assert api.status()["balanced"] is False
    audited = len(_events(api, "command"))
    api.command("auto_balance")                                    # auto_balance takes no parameters
    assert api.wait_status(lambda s: s["phase"] == "idle", 20.0, "the worker to be idle")["balanced"]
    events = _events(api, "command")                               # newest first
    new = events[:len(events) - audited]
    assert [e["data"] for e in new] == [{"method": "auto_balance", "params": {}}]
    assert new[0]["message"] == "admin: auto_balance"


def test_openapi_docs(api):
    docs = api.get("/docs", None)
    assert docs.status_code == 200 and "swagger-ui" in docs.text.lower()
    schema = api.get("/openapi.json", None)
    assert schema.status_code == 200
    document = schema.json()
    assert document["info"]["title"] == "LBCB Operation Manager"
    paths = document["paths"]
    for path, methods in {"/api/health": {"get"}, "/api/auth/login": {"post"}, "/api/settings": {"get", "put"},
                          "/api/configurations/{name}/load": {"post"}, "/api/runs/{run_id}/export.csv": {"get"},
                          "/api/commands/{method}": {"post"}, "/api/users/{username}": {"patch"}}.items():
        assert methods <= set(paths[path]), path
    assert "LoginRequest" in document["components"]["schemas"]
