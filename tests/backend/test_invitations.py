"""Viewer invitations: create, use, expire, revoke; a guest changes nothing.

The whole backend runs in a TestClient (:func:`api_fixtures.running_app`). An
invitation's expiry is moved into the past in the database, which is what the
passing of its lifetime does.
"""

from __future__ import annotations

import json
import re
from datetime import timedelta

import pytest
from sqlalchemy import func, select, update
from starlette.websockets import WebSocketDisconnect

from api_fixtures import app_routes, running_app
from backend.api.commands import COMMANDS
from backend.db.models import Invitation, User, utcnow

LINK = re.compile(r"/invite/([A-Za-z0-9_-]+)$")
NOT_GUEST_ROUTES = {("POST", "/api/auth/logout"), ("POST", "/api/auth/login"),
                    ("GET", "/invite/{token}"), ("POST", "/invite/{token}")}
PATH_VALUES = {"name": "x", "username": "viewer1", "run_id": 1, "method": "auto_balance", "hybrid_run_id": 1,
               "box_id": "A",
               "invitation_id": 1, "token": "t" * 43}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("invitations") / "data") as api:
        yield api


def _invite(api, who="admin", **body):
    return api.post("/api/invitations", who, json={"label": "sponsor", "hours": 24, **body})


def _token_of(created: dict) -> str:
    return LINK.search(created["link"]).group(1)


def _use(api, token: str):
    """The guest presses "Watch": the session token from the cookie (cleared from the client after)."""
    response = api.http.post(f"/invite/{token}", follow_redirects=False)
    cookie = response.cookies.get("lbcb_session")
    api.http.cookies.clear()
    return response, cookie


def _guest_headers(session_token: str) -> dict:
    return {"Authorization": f"Bearer {session_token}"}


def _expire(api, invitation_id: int) -> None:
    with api.app.state.sessionmaker() as session:
        session.execute(update(Invitation).where(Invitation.id == invitation_id)
                        .values(expires_at=utcnow() - timedelta(seconds=1)))
        session.commit()


def _events(api, kind: str) -> list[dict]:
    return api.get("/api/events", params={"kind": kind, "limit": 100}).json()


def test_only_an_admin_creates_invitations_and_gets_a_link(api):
    for who in ("operator1", "viewer1"):
        assert _invite(api, who).status_code == 403
    response = _invite(api, label="Sponsor A (NSF)", hours=24)
    assert response.status_code == 201, response.text
    created = response.json()
    assert created["link"].startswith("http://testserver/invite/") and _token_of(created) == created["token"]
    assert created["invitation"]["role"] == "viewer" and created["invitation"]["state"] == "active"
    page = api.http.get(f"/invite/{created['token']}")
    assert page.status_code == 200 and "Sponsor A (NSF)" in page.text and "<form method=\"post\">" in page.text
    assert "set-cookie" not in page.headers                        # looking at the link uses nothing
    assert _events(api, "invitation-create")[0]["data"]["invitation_id"] == created["invitation"]["id"]
    for bad in ({"hours": 0}, {"hours": 24 * 365}, {"label": ""}, {"run_id": 10**6}):
        assert _invite(api, **bad).status_code == 422, bad


def test_a_link_opens_a_viewer_session_without_an_account_and_is_audited(api):
    with api.app.state.sessionmaker() as session:
        users_before = session.scalar(select(func.count()).select_from(User))
    created = _invite(api, label="collaborator").json()
    response, session_token = _use(api, created["token"])
    assert response.status_code == 303 and response.headers["location"] == "/"
    assert session_token
    me = api.http.get("/api/auth/me", headers=_guest_headers(session_token)).json()
    assert me["role"] == "viewer" and me["guest"] is True and me["username"] == "guest: collaborator"
    assert api.http.get("/api/settings", headers=_guest_headers(session_token)).status_code == 200
    with api.app.state.sessionmaker() as session:
        assert session.scalar(select(func.count()).select_from(User)) == users_before
    use = _events(api, "invitation-use")[0]
    assert use["data"]["invitation_id"] == created["invitation"]["id"] and use["data"]["address"]
    listed = {i["id"]: i for i in api.get("/api/invitations").json()}
    assert listed[created["invitation"]["id"]]["uses"] == 1


def _changing_routes(api) -> list[tuple[str, str]]:
    return [(m, p) for m, p, _ in app_routes(api.app)
            if m not in ("GET", "WEBSOCKET") and (m, p) not in NOT_GUEST_ROUTES]


def test_a_guest_cannot_change_anything(api):
    _, session_token = _use(api, _invite(api, label="read-only").json()["token"])
    headers = _guest_headers(session_token)
    before = [e["id"] for e in api.get("/api/events", params={"limit": 1000}).json()]
    routes = _changing_routes(api)
    assert len(routes) >= 12
    for method, path in routes:
        url = re.sub(r"\{(\w+)\}", lambda m: str(PATH_VALUES[m.group(1)]), path)
        response = api.http.request(method, url, headers=headers, json={})
        assert response.status_code == 403, (method, path, response.text)
    for command, spec in COMMANDS.items():
        if spec.role != "viewer":
            assert api.http.post(f"/api/commands/{command}", headers=headers, json={}).status_code == 403
    with api.http.websocket_connect(f"/ws/commands?token={session_token}") as ws:
        ws.send_text(json.dumps({"jsonrpc": "2.0", "id": 1, "method": "pressure", "params": {"level": "high"}}))
        assert ws.receive_json()["error"]["code"] == -32001
    assert [e["id"] for e in api.get("/api/events", params={"limit": 1000}).json()] == before


def test_the_dashboard_shows_a_guest_among_the_watchers(api):
    _, session_token = _use(api, _invite(api, label="watching sponsor").json()["token"])
    with api.http.websocket_connect(f"/ws/telemetry?token={session_token}") as ws:
        ws.send_text(json.dumps({"signals": ["time"], "rate_hz": 20, "history_s": 0}))
        assert ws.receive_json()["type"] == "history"
        watchers = api.get("/api/watchers", "operator1").json()
        assert api.get("/api/watchers", "viewer1").status_code == 403
        guest = [w for w in watchers if w["who"] == "guest: watching sponsor"]
        assert len(guest) == 1 and guest[0]["kind"] == "invitation" and guest[0]["since"]
    assert not [w for w in api.get("/api/watchers").json() if w["who"] == "guest: watching sponsor"]


def test_an_expired_invitation_ends_its_sessions_and_its_link_says_so(api):
    created = _invite(api, label="late").json()
    _, session_token = _use(api, created["token"])
    _expire(api, created["invitation"]["id"])
    assert api.http.get("/api/auth/me", headers=_guest_headers(session_token)).status_code == 401
    page = api.http.get(f"/invite/{created['token']}")
    assert page.status_code == 410 and "expired" in page.text and "Traceback" not in page.text
    response, cookie = _use(api, created["token"])
    assert response.status_code == 410 and cookie is None
    assert _events(api, "invitation-refused")[0]["data"]["invitation_id"] == created["invitation"]["id"]
    assert created["invitation"]["id"] not in {i["id"] for i in api.get("/api/invitations").json()}
    everything = {i["id"]: i for i in api.get("/api/invitations", params={"all": True}).json()}
    assert everything[created["invitation"]["id"]]["state"] == "expired"


def test_a_revoked_invitation_ends_its_sessions_at_once(api):
    created = _invite(api, label="revoked").json()
    invitation_id = created["invitation"]["id"]
    _, session_token = _use(api, created["token"])
    assert api.post(f"/api/invitations/{invitation_id}/revoke", "operator1").status_code == 403
    revoked = api.post(f"/api/invitations/{invitation_id}/revoke")
    assert revoked.status_code == 200 and revoked.json()["state"] == "revoked"
    assert api.http.get("/api/auth/me", headers=_guest_headers(session_token)).status_code == 401
    page = api.http.get(f"/invite/{created['token']}")
    assert page.status_code == 410 and "withdrawn" in page.text
    assert _events(api, "invitation-revoke")[0]["data"] == {"invitation_id": invitation_id, "sessions_ended": 1}
    assert api.post("/api/invitations/999999/revoke").status_code == 404


def test_an_invitation_for_one_run_works_only_while_that_run_is_open(api):
    api.give_control("admin")
    run = api.post("/api/runs", json={"specimen_name": "invited run"}).json()
    created = _invite(api, label="run guest", run_id=run["id"]).json()
    _, session_token = _use(api, created["token"])
    me = api.http.get("/api/auth/me", headers=_guest_headers(session_token)).json()
    assert me["run_id"] == run["id"]
    assert api.post("/api/runs/stop", json={"exit_status": "success"}).status_code == 200
    assert api.http.get("/api/auth/me", headers=_guest_headers(session_token)).status_code == 401
    page = api.http.get(f"/invite/{created['token']}")
    assert page.status_code == 410 and "ended" in page.text
    assert _invite(api, run_id=run["id"]).status_code == 422          # an ended run opens nothing


def test_a_guest_may_log_out(api):
    _, session_token = _use(api, _invite(api, label="leaving").json()["token"])
    assert api.http.post("/api/auth/logout", headers=_guest_headers(session_token)).status_code == 200
    assert api.http.get("/api/auth/me", headers=_guest_headers(session_token)).status_code == 401


def test_a_revoked_guest_is_cut_off_its_open_telemetry(api):
    created = _invite(api, label="streaming").json()
    _, session_token = _use(api, created["token"])
    with api.http.websocket_connect(f"/ws/telemetry?token={session_token}") as ws:
        ws.send_text(json.dumps({"signals": ["time"], "rate_hz": 20, "history_s": 0}))
        assert ws.receive_json()["type"] == "history"
        assert api.post(f"/api/invitations/{created['invitation']['id']}/revoke").status_code == 200
        # the session cache learns of it within its refresh (5-10 s): 20 Hz for up to 60 s
        with pytest.raises(WebSocketDisconnect) as closed:
            for _ in range(1200):
                ws.receive_json()
    assert closed.value.code == 1008
