"""Handing control over (backend.services.control_handover, backend.runtime.control_watch):
requests and their answers, the lapse, the holder's session ending (logout, expiry, idle,
pages closed past the watchdog), the admin's takeover with a reason; the box holds at
each involuntary change of holder (the worker's ``cancel``), pressure unchanged."""

from __future__ import annotations

import time
from datetime import timedelta

import pytest
from sqlalchemy import select, update

from api_fixtures import running_app, wait_until
from backend.db.models import LoginSession, User, utcnow

REQUEST_TIMEOUT_S = 4.0
WATCHDOG_S = 2.0
SLOW = {"ramp_time_s": 600.0, "hold_time_s": 0.3}     # a step still ramping when control changes
MOVING = ("ramp", "converge", "hold")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("control-handover") / "data",
                     control_request_timeout_s=REQUEST_TIMEOUT_S, control_socket_watchdog_s=WATCHDOG_S) as api:
        yield api


@pytest.fixture
def fresh(api):
    """Nobody requesting, nobody in control, the box at rest, before and after the test."""
    def settle():
        for who in ("operator1", "operator2", "admin"):
            api.post("/api/control/request/withdraw", who)
        api.nobody_in_control()
    settle()
    yield
    settle()


def _control(api, who="admin") -> dict:
    response = api.get("/api/control", who)
    assert response.status_code == 200, response.text
    return response.json()


def _events(api, kind: str) -> list[dict]:
    return api.get("/api/events", params={"kind": kind, "limit": 100}).json()


def _start_slow_step(api, who: str) -> None:
    """Control to ``who``, the box ready, and a 1 mm step ramping over 20 s."""
    state = api.ready(who)
    target = list(state["target_pose"])
    target[0] += 1e-3
    assert api.command("step", who, target=target, settings=SLOW).json()["result"]["started"] == "step"
    api.wait_status(lambda s: s["phase"] in MOVING, 10.0, "the step to move")


def _assert_held(api, interruptions_before: int) -> None:
    """The box holds (the step was cancelled, not finished) and pressure is still high."""
    state = api.wait_status(lambda s: s["phase"] not in MOVING, 5.0, "the box to hold")
    assert state["phase"] == "idle" and state["interruptions"] > interruptions_before
    assert state["pressure"] == "high"


def _user(api, name: str, role: str = "operator") -> str:
    """A user of its own (created once), logged in anew: its token."""
    password = f"{name}-password-1"
    exists = name in {u["username"] for u in api.get("/api/users").json()}
    if not exists:
        response = api.post("/api/users", json={"username": name, "password": password, "role": role})
        assert response.status_code == 201, response.text
    api.passwords[name] = password
    api.tokens[name] = api.login(name, password)
    return api.tokens[name]


# ---- request, accept, decline, lapse ------------------------------------------------------------
def test_the_holder_sees_a_request_and_accepting_hands_over_with_the_box_held(api, fresh):
    _start_slow_step(api, "operator1")
    before = api.status()["interruptions"]
    asked = api.post("/api/control/request", "operator2")
    assert asked.status_code == 200, asked.text
    seen = _control(api, "operator1")
    assert seen["holder"] == "operator1"
    assert seen["request"]["by"] == "operator2" and seen["request"]["to"] == "operator1"
    assert 0 < seen["request"]["seconds_left"] <= REQUEST_TIMEOUT_S == seen["request_timeout_s"]
    assert [n["message"] for n in seen["notices"] if n["kind"] == "control-request"][-1] == \
        f"operator2 asks for control: accept or decline in the status bar within {REQUEST_TIMEOUT_S:g} s"
    assert not any(n["kind"] == "control-request" for n in _control(api, "viewer1")["notices"])   # the holder's
    assert api.post("/api/control/request", "operator2").status_code == 200        # asking again: the same
    assert api.post("/api/control/request/accept", "operator2").status_code == 409   # only the holder answers
    accepted = api.post("/api/control/request/accept", "operator1")
    assert accepted.status_code == 200 and accepted.json() == {"holder": "operator2"}
    _assert_held(api, before)
    after = _control(api, "operator2")
    assert after["holder"] == "operator2" and after["request"] is None
    assert any("operator1 handed control to operator2" in n["message"] and "motion cancelled" in n["message"]
               for n in after["notices"])
    handover = _events(api, "control-handover")[0]
    assert handover["data"]["previous"] == "operator1" and handover["data"]["holder"] == "operator2"
    assert handover["data"]["held"]["cancelled"] is True
    request = _events(api, "control-request")[0]
    assert request["message"] == "operator2 asked operator1 for control"
    # the new holder moves the box; the old one may not
    assert api.command("cancel", "operator1", expect=409)
    api.command("cancel", "operator2")


def test_declining_keeps_control_and_tells_the_requester(api, fresh):
    api.give_control("operator1")
    assert api.post("/api/control/request", "operator2").status_code == 200
    assert api.post("/api/control/request/decline", "operator1").status_code == 200
    assert _control(api)["holder"] == "operator1" and _control(api)["request"] is None
    told = [n["message"] for n in _control(api, "operator2")["notices"]]
    assert "operator1 declined operator2's request for control" in told
    assert not any("declined" in n["message"] for n in _control(api, "viewer1")["notices"])   # the requester's
    assert _events(api, "control-decline")[0]["data"] == {"by": "operator2", "holder": "operator1"}
    assert api.post("/api/control/request/decline", "operator1").status_code == 409           # none waits


def test_an_unanswered_request_lapses_and_both_are_told(api, fresh):
    api.give_control("operator1")
    assert api.post("/api/control/request", "operator2").status_code == 200
    wait_until(lambda: _control(api, "operator1")["request"] is None, REQUEST_TIMEOUT_S + 5, 0.2,
               "the request to lapse")
    assert _control(api)["holder"] == "operator1"
    for who in ("operator1", "operator2"):
        assert any("lapsed" in n["message"] for n in _control(api, who)["notices"]), who
    lapse = _events(api, "control-lapse")[0]
    assert lapse["message"] == ("operator2's request for control lapsed: operator1 did not answer "
                                f"within {REQUEST_TIMEOUT_S:g} s")
    accepted = api.post("/api/control/request/accept", "operator1")
    assert accepted.status_code == 409 and "no request" in accepted.json()["detail"]


def test_requests_refused_when_they_cannot_apply(api, fresh):
    asked = api.post("/api/control/request", "operator2")
    assert asked.status_code == 409 and "nobody holds control" in asked.json()["detail"]
    api.give_control("operator1")
    assert api.post("/api/control/request", "viewer1").status_code == 403
    mine = api.post("/api/control/request", "operator1")
    assert mine.status_code == 409 and "hold control already" in mine.json()["detail"]
    assert api.post("/api/control/request", "operator2").status_code == 200
    second = api.post("/api/control/request", "admin")
    assert second.status_code == 409 and "operator2 asked operator1 for control first" in second.json()["detail"]
    assert api.post("/api/control/request/withdraw", "admin").status_code == 409
    assert api.post("/api/control/request/withdraw", "operator2").status_code == 200
    assert _control(api)["request"] is None and _control(api)["holder"] == "operator1"
    assert _events(api, "control-withdraw")[0]["message"] == "operator2 withdrew their request for control"


def test_releasing_ends_a_waiting_request_and_tells_the_requester(api, fresh):
    api.give_control("operator1")
    assert api.post("/api/control/request", "operator2").status_code == 200
    assert api.post("/api/control/release", "operator1").status_code == 200
    assert _control(api)["request"] is None
    assert any("operator1 released control: claim it now" == n["message"]
               for n in _control(api, "operator2")["notices"])


# ---- the holder's session ends ---------------------------------------------------------------------
def test_logging_out_while_holding_releases_control_and_holds_the_box(api, fresh):
    token = _user(api, "leaver")
    assert api.post("/api/control/claim", "leaver").status_code == 200
    _start_slow_step(api, "leaver")
    before = api.status()["interruptions"]
    assert api.http.post("/api/auth/logout", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    seen = _control(api, "viewer1")
    assert seen["holder"] is None                    # at once, not at the next look of the watch
    _assert_held(api, before)
    assert any(n["message"].startswith("leaver left (logged out): control is free; motion cancelled")
               for n in seen["notices"])
    ended = _events(api, "control-session-ended")[0]
    assert ended["data"]["cause"] == "logged out" and ended["data"]["held"]["cancelled"] is True
    assert api.post("/api/control/claim", "operator2").status_code == 200          # free for anyone


@pytest.mark.parametrize("ended", ["expired", "idle"])
def test_a_holder_whose_sessions_end_loses_control(api, fresh, ended):
    name = f"ending-{ended}"
    _user(api, name)
    assert api.post("/api/control/claim", name).status_code == 200
    with api.app.state.sessionmaker() as session:
        user_id = session.scalar(select(User.id).where(User.username == name))
        past = utcnow() - timedelta(hours=2)
        values = {"expires_at": past} if ended == "expired" else {"last_seen": past}
        session.execute(update(LoginSession).where(LoginSession.user_id == user_id).values(**values))
        session.commit()
    wait_until(lambda: _control(api)["holder"] is None, 10.0, 0.1, "the watch to release control")
    cause = _events(api, "control-session-ended")[0]["data"]["cause"]
    assert cause == ("session expired" if ended == "expired" else "idle for 30 min")


def test_the_holder_s_pages_closed_past_the_watchdog_release_control(api, fresh):
    token = _user(api, "closer")
    assert api.post("/api/control/claim", "closer").status_code == 200
    time.sleep(WATCHDOG_S + 1.5)           # no page ever opened (a script): the session timeouts alone
    assert _control(api)["holder"] == "closer"
    with api.http.websocket_connect(f"/ws/commands?token={token}") as ws:
        ws.send_json({"jsonrpc": "2.0", "id": 1, "method": "status"})
        assert "result" in ws.receive_json()
        time.sleep(WATCHDOG_S + 1.5)       # a page open: it keeps control
        assert _control(api)["holder"] == "closer"
    closed = time.monotonic()
    wait_until(lambda: _control(api)["holder"] is None, WATCHDOG_S + 10.0, 0.1, "the watchdog to release")
    assert time.monotonic() - closed >= WATCHDOG_S - 0.1
    assert _events(api, "control-session-ended")[0]["data"]["cause"] == f"no page open for {WATCHDOG_S:g} s"


# ---- the admin's takeover -----------------------------------------------------------------------
@pytest.mark.parametrize("params, body", [
    ({"force": "true"}, None),                                   # no reason
    ({"force": "true", "reason": ""}, None),
    ({"force": "true", "reason": "   "}, None),
    ({"force": "true", "reason": "x" * 201}, None),
    ({"force": "true"}, {"reason": ""}),
    ({"force": "true"}, {"reason": "y" * 201}),
])
def test_a_takeover_without_a_fit_reason_is_refused_and_changes_nothing(api, fresh, params, body):
    api.give_control("operator1")
    events = len(api.get("/api/events", params={"limit": 1000}).json())
    refused = api.post("/api/control/claim", "admin", params=params, json=body)
    assert refused.status_code == 422, refused.text
    assert _control(api)["holder"] == "operator1"
    assert len(api.get("/api/events", params={"limit": 1000}).json()) == events


def test_an_admin_takes_over_with_a_reason_the_box_held_and_the_holder_told(api, fresh):
    _start_slow_step(api, "operator1")
    before = api.status()["interruptions"]
    assert api.post("/api/control/claim", "operator2",
                    params={"force": "true", "reason": "mine now"}).status_code == 403
    reason = "the specimen shows a crack: inspection"
    taken = api.post("/api/control/claim", "admin", params={"force": "true"}, json={"reason": f"  {reason} "})
    assert taken.status_code == 200 and taken.json() == {"holder": "admin"}
    _assert_held(api, before)
    told = [n["message"] for n in _control(api, "operator1")["notices"]]
    assert any(m.startswith(f"admin admin took control from operator1: {reason}; motion cancelled") for m in told)
    event = _events(api, "control-takeover")[0]
    assert event["message"] == f"admin took control over from operator1: {reason}"
    assert event["data"]["reason"] == reason and event["data"]["held"]["cancelled"] is True


# ---- the watch's memory (no server) -------------------------------------------------------------
def test_the_watchdog_watches_each_lease_afresh_even_the_same_holder_s_next_one():
    """A holder's page closed, then control released and claimed again by the same holder
    between two looks (a script after a browser): the new lease's clock starts at zero,
    and a holder who never opened a page is never released by it."""
    from types import SimpleNamespace

    from backend.api.socket_quota import SocketQuota
    from backend.runtime.control_watch import ControlWatch, HolderSessions

    quota = SocketQuota()
    app = SimpleNamespace(state=SimpleNamespace(settings=SimpleNamespace(control_socket_watchdog_s=WATCHDOG_S),
                                                socket_quota=quota))
    watch = ControlWatch(app)
    first = HolderSessions(7, utcnow(), ["page", "script"], None)
    quota.acquire("page")
    assert watch.verdict(first, 0.0) is None
    quota.release("page")                                    # the browser closed
    assert watch.verdict(first, 1.0) is None
    assert watch.verdict(first, 1.0 + WATCHDOG_S) == f"no page open for {WATCHDOG_S:g} s"
    again = HolderSessions(7, first.since + timedelta(seconds=5), ["script"], None)
    for now in (1.0 + WATCHDOG_S, 100.0, 1000.0):
        assert watch.verdict(again, now) is None             # no page seen for this lease
    ended = HolderSessions(7, again.since, ["script"], "session expired")
    assert watch.verdict(ended, 1001.0) == "session expired"


# ---- the account changed under the holder --------------------------------------------------------
@pytest.mark.parametrize("change", [{"disabled": True}, {"role": "viewer"}])
def test_disabling_or_demoting_the_holder_releases_control_with_the_box_held(api, fresh, change):
    name = "demoted" + ("d" if "disabled" in change else "v")
    _user(api, name)
    _start_slow_step(api, name)
    before = api.status()["interruptions"]
    response = api.patch(f"/api/users/{name}", json=change)
    assert response.status_code == 200, response.text
    assert _control(api)["holder"] is None
    _assert_held(api, before)
    assert any(f"{name} lost control (admin changed the account)" in n["message"] and "the box holds"
               in n["message"] for n in _control(api)["notices"])


# ---- remote control ends with the holder who switched it on -------------------------------------
@pytest.mark.parametrize("how", ["logout", "takeover", "accept"])
def test_a_change_of_holder_switches_remote_control_off(api, fresh, how):
    api.give_control("operator1")
    switched = api.post("/api/gateway/remote-control", "operator1", json={"enabled": True})
    assert switched.status_code == 200 and switched.json()["remote_control"] is True, switched.text
    if how == "logout":
        name = "remoteleaver"
        _user(api, name)
        api.give_control(name)
        assert api.post("/api/gateway/remote-control", name, json={"enabled": True}).status_code == 200
        assert api.post("/api/auth/logout", name).status_code in (200, 204)
    elif how == "takeover":
        taken = api.post("/api/control/claim", "admin", params={"force": "true", "reason": "remote check"})
        assert taken.status_code == 200, taken.text
    else:
        assert api.post("/api/control/request", "operator2").status_code == 200
        assert api.post("/api/control/request/accept", "operator1").status_code == 200
    assert api.get("/api/gateway").json()["remote_control"] is False
    event = _events(api, "remote-control")[0]
    assert event["message"].startswith("remote control disabled: ") and event["data"]["enabled"] is False


def test_a_plain_release_leaves_remote_control_as_it_was(api, fresh):
    api.give_control("operator1")
    assert api.post("/api/gateway/remote-control", "operator1", json={"enabled": True}).status_code == 200
    assert api.post("/api/control/release", "operator1").status_code == 200
    assert api.get("/api/gateway").json()["remote_control"] is True
    api.give_control("operator1")
    assert api.post("/api/gateway/remote-control", "operator1", json={"enabled": False}).status_code == 200
