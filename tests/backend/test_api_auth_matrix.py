"""Who may do what, for every route in the app's own route table.

The parameters come from ``create_app(...)``'s routes (walked at import, no
lifespan), so a route added later is in the matrix without anyone editing it:
every state-changing route (a method other than GET, or a websocket) must refuse
anonymous users and viewers; every GET route must let a viewer read (or be on
the short, explicit lists below). The worker commands behind
``/api/commands/{method}`` are expanded from ``COMMANDS``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from starlette.websockets import WebSocketDisconnect

from api_fixtures import app_routes, depends_on, running_app
from backend.api import deps
from backend.api.commands import COMMANDS
from backend.app import create_app
from backend.core.config import Settings

ROUTES = app_routes(create_app(Settings(data_dir=Path("/nonexistent/api-matrix")), start_worker=False))
DOCS = {("GET", "/openapi.json"), ("GET", "/docs"), ("GET", "/docs/oauth2-redirect"), ("GET", "/redoc")}
PUBLIC = DOCS | {("GET", "/api/health"), ("POST", "/api/auth/login"), ("GET", "/"),   # "/": the dashboard page
                 ("GET", "/favicon.svg")}
ADMIN_ONLY_READS = {("GET", "/api/users"), ("GET", "/api/invitations")}
OPERATOR_READS = {("GET", "/api/watchers")}                   # who is watching: not for the viewers themselves
# An invitation link's pages: no login, the token in the path is the credential (tests/remote/test_invitations.py).
INVITATION_LINKS = {("GET", "/invite/{token}"), ("POST", "/invite/{token}")}
VIEWER_MAY_CHANGE = {("POST", "/api/auth/logout")}           # everybody may end their own session
NO_CONTROL_NEEDED = {"status", "estop", "reset_timing", "stiffness_status"}   # the only commands a non-holder may send
PATH_VALUES = {"name": "matrix-config", "username": "viewer1", "run_id": None, "method": "auto_balance",
               "hybrid_run_id": None, "invitation_id": 1, "token": "not-an-invitation-token-0123456789abcdef",
               "box_id": "A"}

HTTP = [(m, p) for m, p, _ in ROUTES if m != "WEBSOCKET" and (m, p) not in INVITATION_LINKS]
CHANGING = [(m, p) for m, p in HTTP if m != "GET" and (m, p) not in PUBLIC]
READS = [(m, p) for m, p in HTTP if m == "GET" and (m, p) not in PUBLIC]
WEBSOCKETS = [p for m, p, _ in ROUTES if m == "WEBSOCKET"]
NEEDS_CONTROL = [(m, p) for m, p, r in ROUTES if m != "WEBSOCKET" and depends_on(r, deps._in_control)]
OPERATOR_COMMANDS = sorted(c for c, spec in COMMANDS.items() if spec.role != "viewer")
CONTROL_COMMANDS = sorted(c for c, spec in COMMANDS.items() if spec.needs_control)


def _ids(pairs):
    return [f"{m} {p}" for m, p in pairs]


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("api-matrix") / "data") as api:
        # something for every path parameter to name
        saved = api.post("/api/configurations", json={"name": PATH_VALUES["name"], "document": {}})
        assert saved.status_code == 201, saved.text
        api.give_control("admin")                       # runs need control
        run = api.post("/api/runs", json={"specimen_name": "matrix"})
        assert run.status_code == 201, run.text
        assert api.post("/api/runs/stop", json={}).status_code == 200
        api.run_id = run.json()["id"]
        example = api.get("/api/hybrid/examples").json()[0]["model"]
        hybrid = api.post("/api/hybrid/runs", json={"model": example})
        assert hybrid.status_code == 201, hybrid.text
        api.hybrid_run_id = hybrid.json()["id"]
        yield api


def _url(api, path: str) -> str:
    values = {**PATH_VALUES, "run_id": api.run_id, "hybrid_run_id": api.hybrid_run_id}
    return re.sub(r"\{(\w+)\}", lambda m: str(values[m.group(1)]), path)


def _event_ids(api) -> list[int]:
    return [e["id"] for e in api.get("/api/events", params={"limit": 1000}).json()]


# ---- the table itself -------------------------------------------------------------------------------
def test_the_route_table_is_what_the_matrix_expects():
    paths = {p for _, p, _ in ROUTES}
    assert len(CHANGING) >= 12 and len(READS) >= 12 and WEBSOCKETS, (CHANGING, READS, WEBSOCKETS)
    for method, path in PUBLIC | ADMIN_ONLY_READS | OPERATOR_READS | VIEWER_MAY_CHANGE:
        assert (method, path) in HTTP, f"{method} {path} is listed here but the app has no such route"
    for path in paths:
        unknown = set(re.findall(r"\{(\w+)\}", path)) - set(PATH_VALUES)
        assert not unknown, f"{path}: give the matrix a value for {unknown}"
    assert {("PUT", "/api/settings"), ("POST", "/api/configurations/{name}/load"),
            ("POST", "/api/runs"), ("POST", "/api/runs/stop")} <= set(NEEDS_CONTROL)
    # a command that skips the control check must be a deliberate, listed exception
    assert {c for c, spec in COMMANDS.items() if not spec.needs_control} <= NO_CONTROL_NEEDED
    assert set(WEBSOCKETS) <= set(WEBSOCKET_VIEWER_PROBES), "a new websocket: tell the matrix what a viewer may do"


# ---- anonymous ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("method, path", CHANGING, ids=_ids(CHANGING))
def test_anonymous_cannot_change_anything(api, method, path):
    before = _event_ids(api)
    for headers in ({}, {"Authorization": "Bearer not-a-session"}, {"Cookie": "lbcb_session=not-a-session"}):
        response = api.http.request(method, _url(api, path), headers=headers, json={})
        assert response.status_code == 401, (headers, response.status_code, response.text)
    api.http.cookies.clear()
    assert _event_ids(api) == before


@pytest.mark.parametrize("method, path", READS, ids=_ids(READS))
def test_anonymous_cannot_read(api, method, path):
    assert api.request(method, _url(api, path), None).status_code == 401


@pytest.mark.parametrize("method, path", sorted(PUBLIC - {("POST", "/api/auth/login")}),
                         ids=_ids(sorted(PUBLIC - {("POST", "/api/auth/login")})))
def test_public_routes_need_no_login(api, method, path):
    assert api.request(method, path, None).status_code == 200


@pytest.mark.parametrize("method", sorted(m for m, _ in INVITATION_LINKS))
def test_an_unknown_invitation_link_answers_a_page_and_opens_nothing(api, method):
    response = api.request(method, _url(api, "/invite/{token}"), None)
    assert response.status_code == 404 and "not known" in response.text
    assert response.headers["content-type"].startswith("text/html") and "set-cookie" not in response.headers


@pytest.mark.parametrize("path", WEBSOCKETS)
def test_anonymous_websockets_are_closed_with_policy_violation(api, path):
    for query in ("", "?token=not-a-session"):
        with pytest.raises(WebSocketDisconnect) as closed:
            with api.http.websocket_connect(path + query):
                pass                                    # accepted: no exception, the test fails
        assert closed.value.code == 1008, query


# ---- viewers -------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method, path", CHANGING, ids=_ids(CHANGING))
def test_a_viewer_cannot_change_anything(api, method, path):
    if (method, path) in VIEWER_MAY_CHANGE:
        token = api.login("viewer1")
        response = api.http.request(method, _url(api, path), headers={"Authorization": f"Bearer {token}"}, json={})
        assert response.status_code == 200, response.text
        return
    before = _event_ids(api)
    response = api.request(method, _url(api, path), "viewer1", json={})
    assert response.status_code == 403, response.text
    assert _event_ids(api) == before                   # nothing happened, so nothing was audited


@pytest.mark.parametrize("command", OPERATOR_COMMANDS)
def test_a_viewer_cannot_send_worker_commands(api, command):
    before = api.status()
    response = api.post(f"/api/commands/{command}", "viewer1", json={})
    assert response.status_code == 403, response.text
    after = api.status()
    assert (after["phase"], after["pressure"], after["fault"]) == (before["phase"], before["pressure"],
                                                                   before["fault"])


@pytest.mark.parametrize("method, path", READS, ids=_ids(READS))
def test_a_viewer_can_read(api, method, path):
    response = api.request(method, _url(api, path), "viewer1")
    if (method, path) in ADMIN_ONLY_READS:
        assert response.status_code == 403
        assert api.request(method, _url(api, path), "operator1").status_code == 403
        assert api.request(method, _url(api, path), "admin").status_code == 200
    elif (method, path) in OPERATOR_READS:
        assert response.status_code == 403
        assert api.request(method, _url(api, path), "operator1").status_code == 200
    else:
        assert response.status_code == 200, response.text


def test_a_viewer_can_ask_the_worker_for_its_status(api):
    for command, spec in COMMANDS.items():
        if spec.role == "viewer":
            response = api.post(f"/api/commands/{command}", "viewer1")
            assert response.status_code == 200, (command, response.text)


def _telemetry_probe(api, ws) -> None:
    ws.send_text(json.dumps({"signals": ["time"], "rate_hz": 20, "history_s": 0.5}))
    assert ws.receive_json()["type"] == "history"
    assert ws.receive_json()["type"] == "sample"        # read-only: viewers may watch


def _commands_probe(api, ws) -> None:
    for k, command in enumerate(OPERATOR_COMMANDS):
        ws.send_text(json.dumps({"jsonrpc": "2.0", "id": k, "method": command, "params": {}}))
        reply = ws.receive_json()
        assert reply["id"] == k and reply["error"]["code"] == -32001, (command, reply)
    ws.send_text(json.dumps({"jsonrpc": "2.0", "id": "s", "method": "status"}))
    assert "phase" in ws.receive_json()["result"]


def _viser_probe(api, ws) -> None:
    assert ws.receive_bytes()                           # the 3D scene: viewers may watch; it commands nothing


WEBSOCKET_VIEWER_PROBES = {"/ws/telemetry": _telemetry_probe, "/ws/commands": _commands_probe,
                           "/viser": _viser_probe}


@pytest.mark.parametrize("path", WEBSOCKETS)
def test_what_a_viewer_may_do_on_each_websocket(api, path):
    probe = WEBSOCKET_VIEWER_PROBES[path]
    before = _event_ids(api)
    with api.http.websocket_connect(f"{path}?token={api.tokens['viewer1']}") as ws:
        probe(api, ws)
    assert _event_ids(api) == before


# ---- operators without control ----------------------------------------------------------------------------
@pytest.mark.parametrize("method, path", NEEDS_CONTROL, ids=_ids(NEEDS_CONTROL))
def test_an_operator_without_control_is_refused(api, method, path):
    api.give_control("admin")
    before = _event_ids(api)
    response = api.request(method, _url(api, path), "operator1", json={})
    assert response.status_code == 409, response.text
    assert "does not hold control" in response.json()["detail"]
    assert _event_ids(api) == before


@pytest.mark.parametrize("command", CONTROL_COMMANDS)
def test_motion_commands_need_control(api, command):
    for holder in ("admin", None):                      # someone else holds control, or nobody
        if holder is None:
            api.nobody_in_control()
        else:
            api.give_control(holder)
        before = api.status()
        response = api.post(f"/api/commands/{command}", "operator1", json={})
        assert response.status_code == 409, (holder, response.text)
        assert "claim control first" in response.json()["detail"]
        after = api.status()
        assert (after["phase"], after["pressure"]) == (before["phase"], before["pressure"])


def test_estop_works_for_any_operator_without_control(api):
    state = api.ready("admin")                          # admin holds control, pressure high
    assert state["pressure"] == "high"
    response = api.post("/api/commands/estop", "operator2")
    assert response.status_code == 200, response.text
    assert response.json() == {"result": {"estop": True}}
    stopped = api.wait_status(lambda s: s["phase"] == "e-stop", 5.0, "the e-stop")
    assert stopped["pressure"] == "off" and stopped["fault"] == "e-stop"
    event = api.get("/api/events", params={"kind": "command"}).json()[0]
    assert event["message"] == "operator2: estop"
    assert api.get("/api/control").json()["holder"] == "admin"     # control did not move
    # only the holder resets the fault
    assert api.post("/api/commands/fault_reset", "operator2").status_code == 409
    assert api.post("/api/commands/fault_reset", "admin").status_code == 200
    assert api.status()["phase"] == "idle"
    assert api.post("/api/commands/estop", "viewer1").status_code == 403
