"""The API on bad input: the limits, the error mapping, no 500s, a command's answer, authorization.

The app runs without a worker; a :class:`FakeBridge` stands in for the link to
it, so a test decides what the worker answers (or raises) and sees what was
sent. One app per module; each test resets the bridge and whatever it changes.
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from sqlalchemy.exc import OperationalError

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from backend.api import errors
from backend.runtime.bridge import WorkerUnavailable
from backend.services import audit, configurations, worker_settings
from control_worker.limit_settings import LimitSettings
from control_worker.worker.client import WorkerError
from control_worker.worker.config import WorkerConfig

OPERATOR_PASSWORD = "errors-operator-password"
BEYOND_INT64 = 2**64
ROUTES_DIR = Path(__file__).resolve().parents[2] / "backend" / "api" / "routes"


class FakeBridge:
    """The worker link: records calls; ``replies[method]`` is a result or an exception to raise."""

    connected = True

    def __init__(self):
        self.calls: list[tuple[str, dict]] = []
        self.replies: dict[str, object] = {}

    def call(self, method: str, params: dict | None = None, timeout_s: float = 10.0):
        self.calls.append((method, params or {}))
        reply = self.replies.get(method, {"ok": True})
        if isinstance(reply, BaseException):
            raise reply
        return reply


class Backend:
    def __init__(self, client, bridge: FakeBridge):
        self.client, self.bridge, self.tokens = client, bridge, {}

    def login(self, username: str, password: str) -> None:
        response = self.client.post("/api/auth/login", json={"username": username, "password": password})
        assert response.status_code == 200, response.text
        self.client.cookies.clear()
        self.tokens[username] = response.json()["token"]

    def request(self, method: str, path: str, who: str | None = "admin", **kwargs):
        headers = {**kwargs.pop("headers", {}),
                   **({} if who is None else {"Authorization": f"Bearer {self.tokens[who]}"})}
        return self.client.request(method, path, headers=headers, **kwargs)

    def raw(self, method: str, path: str, text: str, who: str = "admin"):
        """A body sent as it is (NaN, Infinity: JSON that Python writes and reads)."""
        return self.request(method, path, who, content=text, headers={"Content-Type": "application/json"})

    def control_to(self, who: str) -> None:
        assert self.request("POST", "/api/control/claim", "admin",
                            params={"force": "true", "reason": "test set-up"}).status_code == 200
        if who != "admin":
            assert self.request("POST", "/api/control/release", "admin").status_code == 200
            assert self.request("POST", "/api/control/claim", who).status_code == 200

    def events(self, kind: str) -> list[dict]:
        response = self.request("GET", "/api/events", params={"kind": kind, "limit": 1000})
        assert response.status_code == 200, response.text
        return response.json()

    def settings(self) -> dict:
        return self.request("GET", "/api/settings").json()


@pytest.fixture(scope="module")
def app_backend(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("api-errors") / "data") as client:
        state = client.app.state
        real, fake = state.bridge, FakeBridge()
        state.bridge = fake
        try:
            backend = Backend(client, fake)
            backend.login("admin", ADMIN_PASSWORD)
            for name in ("operator1", "operator2"):
                created = backend.request("POST", "/api/users", json={
                    "username": name, "password": OPERATOR_PASSWORD, "role": "operator"})
                assert created.status_code == 201, created.text
                backend.login(name, OPERATOR_PASSWORD)
            yield backend
        finally:
            state.bridge = real


@pytest.fixture
def backend(app_backend):
    app_backend.bridge.calls.clear()
    app_backend.bridge.replies.clear()
    yield app_backend
    state = app_backend.client.app.state
    state.worker_config = WorkerConfig()
    app_backend.control_to("admin")
    if any(r["stopped_at"] is None for r in app_backend.request("GET", "/api/runs").json()):
        assert app_backend.request("POST", "/api/runs/stop", json={}).status_code == 200


def _no_input_echoed(response, *fragments: str) -> None:
    """A 422 whose body is valid JSON, lists loc/msg/type only, and repeats none of ``fragments``."""
    assert response.status_code == 422, response.text
    body = json.loads(response.text)
    details = body["detail"]
    assert isinstance(details, list) and details
    for detail in details:
        assert set(detail) == {"loc", "msg", "type"}, detail
    for fragment in fragments:
        assert fragment not in response.text


# ---- no request produces a 500 ---------------------------------------------------------------------
@pytest.mark.parametrize("path, params", [
    (f"/api/runs/{BEYOND_INT64}", {}),
    (f"/api/runs/{BEYOND_INT64}/steps", {}),
    (f"/api/runs/{BEYOND_INT64}/samples", {}),
    (f"/api/runs/{BEYOND_INT64}/export.csv", {}),
    ("/api/runs", {"offset": BEYOND_INT64}),
    ("/api/events", {"run_id": BEYOND_INT64}),
    ("/api/events", {"offset": BEYOND_INT64}),
    ("/api/configurations/some-name", {"version": BEYOND_INT64}),
    ("/api/configurations/some-name/export", {"version": BEYOND_INT64}),
])
def test_integers_beyond_int64_are_422(backend, path, params):
    _no_input_echoed(backend.request("GET", path, params=params))


def test_a_configuration_version_beyond_int64_in_a_body_is_422(backend):
    backend.control_to("operator1")
    response = backend.request("POST", "/api/runs", "operator1", json={
        "configuration_name": "x", "configuration_version": BEYOND_INT64})
    _no_input_echoed(response)


def test_events_since_needs_a_time_zone(backend):
    _no_input_echoed(backend.request("GET", "/api/events", params={"since": "2026-01-01T00:00:00"}))
    aware = backend.request("GET", "/api/events", params={"since": "2026-01-01T00:00:00Z"})
    assert aware.status_code == 200, aware.text


@pytest.mark.parametrize("number", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_in_bodies_are_422_and_not_echoed(backend, number):
    backend.control_to("admin")
    before = backend.settings()
    _no_input_echoed(backend.raw("PUT", "/api/settings", f'{{"heartbeat_timeout_s": {number}}}'))
    _no_input_echoed(backend.raw("PUT", "/api/settings", f'{{"ramp_hold": {{"ramp_time_s": {number}}}}}'))
    _no_input_echoed(backend.raw("POST", "/api/configurations",
                                 f'{{"name": "nan-doc", "document": {{"heartbeat_timeout_s": {number}}}}}'))
    _no_input_echoed(backend.raw("POST", "/api/commands/step", f'{{"target": [{number}, 0, 0, 0, 0, 0]}}'))
    _no_input_echoed(backend.raw("POST", "/api/commands/status", f'{{"x": {number}}}'))
    _no_input_echoed(backend.request("GET", "/api/runs/1/samples", params={"t_from": number.lower()}))
    assert backend.bridge.calls == []                    # nothing reached the worker
    assert backend.settings() == before


def test_a_validation_error_never_echoes_the_input(backend):
    secret = "s3cret-" * 200                                 # 1400 characters: beyond the field's bound
    response = backend.request("POST", "/api/auth/login", None, json={"username": "admin", "password": secret * 2})
    _no_input_echoed(response, "s3cret-")
    long_key = "k" * 5000
    response = backend.request("PUT", "/api/settings", json={long_key: 1})
    assert response.status_code in (409, 422), response.text       # not in control, or refused
    assert long_key not in response.text


def test_16_concurrent_saves_of_one_name_are_201_or_409(backend):
    def save(i):
        return backend.request("POST", "/api/configurations", "operator1",
                               json={"name": "contended", "document": {}, "comment": str(i)})

    with ThreadPoolExecutor(16) as pool:
        answers = list(pool.map(save, range(16)))
    assert {a.status_code for a in answers} <= {201, 409}, [a.text for a in answers]
    versions = [a.json()["version"] for a in answers if a.status_code == 201]
    assert len(versions) == len(set(versions)) >= 1


def test_a_concurrent_save_is_409(backend, monkeypatch):
    def collide(*args, **kwargs):
        raise configurations.ConcurrentSave("contended version 2 was saved meanwhile")

    monkeypatch.setattr(configurations, "save", collide)
    response = backend.request("POST", "/api/configurations", "operator1", json={"name": "c", "document": {}})
    assert response.status_code == 409, response.text
    assert "saved meanwhile" in response.json()["detail"]


def test_lists_and_strings_are_bounded(backend):
    backend.control_to("operator1")
    playlist = backend.request("POST", "/api/commands/playlist", "operator1", json={"targets": [0] * 10_001})
    _no_input_echoed(playlist)
    assert backend.bridge.calls == []
    for path, body in (("/api/users", {"username": "u" * 100, "password": "long-enough-password"}),
                       ("/api/users", {"username": "fine-name", "password": "p" * 2000}),
                       ("/api/auth/login", {"username": "u" * 100, "password": "whatever-password"}),
                       ("/api/configurations", {"name": "n" * 101, "document": {}}),
                       ("/api/configurations", {"name": "ok", "document": {}, "comment": "c" * 10_001}),
                       ("/api/configurations", {"name": "ok", "document": {"deep": "x" * 10_001}}),
                       ("/api/runs", {"specimen_notes": "n" * 10_001}),
                       ("/api/runs", {"specimen_name": "n" * 201})):
        _no_input_echoed(backend.request("POST", path, "admin" if path == "/api/users" else "operator1",
                                         json=body))
    nested: list = []
    for _ in range(40):
        nested = [nested]
    _no_input_echoed(backend.request("POST", "/api/commands/status", json={"x": nested}))
    assert backend.bridge.calls == []


# ---- one mapping for HTTP and JSON-RPC ---------------------------------------------------------------
def test_routes_do_not_map_errors_themselves():
    """The exception-to-status table is backend.api.errors; routes raise domain errors only."""
    for module in sorted(ROUTES_DIR.glob("*.py")):
        # pages for a person (the login, an invitation link) answer refusals with pages of their own
        if module.name in ("auth.py", "health.py", "invitation_links.py", "__init__.py"):
            continue
        text = module.read_text()
        assert "HTTPException" not in text and "except " not in text, module.name


def test_http_and_rpc_share_the_mapping(backend):
    cases = [(WorkerError("invalid-params", "target: 6 numbers"), 422, errors.INVALID_PARAMS),
             (WorkerError("busy", "a step is running"), 409, errors.REFUSED),
             (WorkerError("limits-violated", "stroke X1 = 30 mm beyond 25 mm"), 409, errors.REFUSED),
             (WorkerUnavailable("the control worker is not connected"), 503, errors.WORKER_UNAVAILABLE),
             (TimeoutError("10 s"), 504, errors.WORKER_UNAVAILABLE)]
    for exc, status, rpc_code in cases:
        backend.bridge.replies["status"] = exc
        response = backend.request("POST", "/api/commands/status", "operator1")
        assert response.status_code == status, (exc, response.text)
        assert errors.rpc_error(exc)[0] == rpc_code
        assert str(exc) in response.json()["detail"]
    assert errors.rpc_error(KeyError("a bug"))[0] == errors.INTERNAL_ERROR


def _rpc(backend, who: str, request: dict | str) -> dict:
    text = request if isinstance(request, str) else json.dumps(request)
    with backend.client.websocket_connect(
            "/ws/commands", headers={"Authorization": f"Bearer {backend.tokens[who]}"}) as ws:
        ws.send_text(text)
        return ws.receive_json()


def test_json_rpc_answers_with_the_same_mapping(backend):
    backend.bridge.replies["status"] = WorkerError("busy", "a step is running")
    reply = _rpc(backend, "operator1", {"jsonrpc": "2.0", "id": 1, "method": "status"})
    assert reply["error"] == {"code": errors.REFUSED, "message": "busy: a step is running"}
    backend.bridge.replies["status"] = WorkerUnavailable("the control worker is not connected")
    assert _rpc(backend, "operator1", {"jsonrpc": "2.0", "id": 2, "method": "status"})["error"]["code"] \
        == errors.WORKER_UNAVAILABLE
    assert _rpc(backend, "operator1", {"jsonrpc": "2.0", "id": 3, "method": "nope"})["error"]["code"] \
        == errors.METHOD_NOT_FOUND
    backend.bridge.calls.clear()
    for params in ('{"target": [NaN, 0, 0, 0, 0, 0]}', '{"targets": [' + ", ".join(["0"] * 10_001) + "]}"):
        text = '{"jsonrpc": "2.0", "id": 4, "method": "playlist", "params": ' + params + "}"
        assert _rpc(backend, "operator1", text)["error"]["code"] == errors.INVALID_PARAMS
    assert backend.bridge.calls == []


def test_refusals_before_the_worker(backend):
    assert backend.request("POST", "/api/commands/no_such_thing").status_code == 404
    backend.control_to("admin")
    refused = backend.request("POST", "/api/commands/jog", "operator1", json={})
    assert refused.status_code == 409 and "claim control first" in refused.json()["detail"]
    assert backend.bridge.calls == []


# ---- a sent command's answer is the worker's --------------------------------------------------------------
def _failing_audit(monkeypatch):
    def disk_full(*args, **kwargs):
        raise OperationalError("INSERT INTO events", {}, Exception("database or disk is full"))

    monkeypatch.setattr(audit, "record", disk_full)
    monkeypatch.setattr(audit, "add", disk_full)


def test_a_command_the_worker_took_is_200_when_its_audit_fails(backend, monkeypatch):
    backend.control_to("operator1")
    backend.bridge.replies["cancel"] = {"cancelled": True}
    _failing_audit(monkeypatch)
    response = backend.request("POST", "/api/commands/cancel", "operator1")
    assert response.status_code == 200, response.text
    assert response.json() == {"result": {"cancelled": True}}
    assert backend.bridge.calls == [("cancel", {"by": "operator operator1"})]


def test_settings_the_worker_took_are_in_use_when_their_audit_fails(backend, monkeypatch):
    backend.control_to("operator1")
    document = {**backend.settings(), "control_point_m": [0.0, 0.0, 0.01]}
    _failing_audit(monkeypatch)
    response = backend.request("PUT", "/api/settings", "operator1", json=document)
    assert response.status_code == 200, response.text
    monkeypatch.undo()
    assert backend.settings()["control_point_m"] == [0.0, 0.0, 0.01]
    assert [m for m, _ in backend.bridge.calls] == ["load_config"]


def test_settings_the_worker_took_are_in_use_when_their_file_cannot_be_written(backend, monkeypatch):
    backend.control_to("operator1")
    document = {**backend.settings(), "control_point_m": [0.0, 0.0, 0.03]}

    def disk_full(path, content, mode=0o600):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(worker_settings, "write_atomic", disk_full)
    response = backend.request("PUT", "/api/settings", "operator1", json=document)
    assert response.status_code == 200, response.text
    assert backend.settings()["control_point_m"] == [0.0, 0.0, 0.03]


# ---- authorization -----------------------------------------------------------------------------------------
def test_runs_start_and_stop_need_control(backend):
    backend.control_to("operator1")
    assert backend.request("POST", "/api/runs", "operator2", json={}).status_code == 409
    started = backend.request("POST", "/api/runs", "operator1", json={"specimen_name": "mine"})
    assert started.status_code == 201, started.text
    refused = backend.request("POST", "/api/runs/stop", "operator2", json={"exit_status": "aborted"})
    assert refused.status_code == 409 and "does not hold control" in refused.json()["detail"]
    runs = backend.request("GET", "/api/runs").json()
    assert runs[0]["id"] == started.json()["id"] and runs[0]["stopped_at"] is None
    assert backend.request("POST", "/api/runs/stop", "operator1", json={}).status_code == 200


@pytest.mark.parametrize("route", ["settings", "configuration"])
def test_changing_the_watchdog_timeout_is_for_admins(backend, route):
    def load(who: str, change: dict):
        document = {**backend.settings(), **change}
        if route == "settings":
            return backend.request("PUT", "/api/settings", who, json=document)
        saved = backend.request("POST", "/api/configurations", "operator1",
                                json={"name": f"watchdog-{route}", "document": document})
        if saved.status_code != 201:
            return saved                        # an invalid document cannot even be saved
        return backend.request("POST", f"/api/configurations/watchdog-{route}/load", who,
                               params={"version": saved.json()["version"]})

    backend.control_to("operator1")
    for timeout in (0.0, 5.0):
        refused = load("operator1", {"heartbeat_timeout_s": timeout})
        assert refused.status_code == 403, refused.text
        assert "heartbeat_timeout_s" in refused.json()["detail"]
    assert backend.settings()["heartbeat_timeout_s"] == 2.0
    assert load("operator1", {"control_point_m": [0.0, 0.0, 0.02]}).status_code == 200   # other settings: fine
    backend.control_to("admin")
    assert load("admin", {"heartbeat_timeout_s": 0.2}).status_code == 422                   # the floor
    assert load("admin", {"heartbeat_timeout_s": 0.0}).status_code == 200                   # off, explicitly
    assert backend.settings()["heartbeat_timeout_s"] == 0.0
    change = backend.events("limits-change")[0]
    assert change["data"]["changes"] == {"heartbeat_timeout_s": {"from": 2.0, "to": 0.0}}


def test_patching_a_user_is_all_or_nothing(backend):
    refused = backend.request("PATCH", "/api/users/admin", json={"password": "a-brand-new-password",
                                                                  "role": "viewer"})
    assert refused.status_code == 409, refused.text                         # the last admin stays
    relogin = backend.client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
    assert relogin.status_code == 200, "the password changed although the request was refused"
    backend.client.cookies.clear()
    assert backend.request("GET", "/api/auth/me").status_code == 200        # the session lives on
    assert backend.request("PATCH", "/api/users/nobody-here", json={"role": "viewer"}).status_code == 404


# ---- limits --------------------------------------------------------------------------------------------------
def _tighter_limits(document: dict) -> dict:
    limits = LimitSettings.for_preset(document["hardware"]["preset"]).model_dump(mode="json")
    limits["following_error_time_s"] = limits["following_error_time_s"] / 2
    return {**document, "limits": limits}


def test_the_settings_schema_has_the_limits(backend):
    schema = backend.request("GET", "/api/settings/schema", "operator1").json()
    assert "limits" in schema["properties"]


def test_changing_limits_is_for_admins_and_audited(backend):
    backend.control_to("operator1")
    document = _tighter_limits(backend.settings())
    refused = backend.request("PUT", "/api/settings", "operator1", json=document)
    assert refused.status_code == 403 and "limits" in refused.json()["detail"], refused.text
    assert backend.bridge.calls == [] and backend.settings()["limits"] is None
    # the preset's defaults written out are the limits in force already: no change, operators may
    same = {**backend.settings(), "limits": LimitSettings.for_preset(document["hardware"]["preset"]).model_dump(mode="json")}
    assert backend.request("PUT", "/api/settings", "operator1", json=same).status_code == 200
    backend.control_to("admin")
    loaded = backend.request("PUT", "/api/settings", "admin", json=document)
    assert loaded.status_code == 200, loaded.text
    assert backend.settings()["limits"] == document["limits"]
    change = backend.events("limits-change")[0]
    assert set(change["data"]["changes"]) == {"limits"} and change["data"]["source"] == "settings"


def test_limits_the_present_pose_violates_are_409_with_the_worker_message(backend):
    backend.control_to("admin")
    before = backend.settings()
    message = "the present state violates the new limits: stroke X1 = 30.0 mm above 25.0 mm"
    backend.bridge.replies["load_config"] = WorkerError("limits-violated", message)
    refused = backend.request("PUT", "/api/settings", "admin", json=_tighter_limits(before))
    assert refused.status_code == 409, refused.text
    assert message in refused.json()["detail"]
    assert backend.settings() == before



# ---- the attach event is stored with the run ------------------------------------------------------
def test_attach_specimen_needs_control_and_its_result_is_audited_with_the_run(backend):
    reply = {"attached": True, "time_s": 12.5, "strokes": [0.001] * 6, "pose": [0.0005, 0, 0, 0, 0, 0]}
    backend.bridge.replies["attach_specimen"] = reply
    backend.control_to("operator1")
    refused = backend.request("POST", "/api/commands/attach_specimen", "operator2")
    assert refused.status_code == 409 and not backend.bridge.calls          # not the holder of control
    run = backend.request("POST", "/api/runs", "operator1", json={"specimen_name": "pier"})
    assert run.status_code == 201, run.text
    response = backend.request("POST", "/api/commands/attach_specimen", "operator1")
    assert response.status_code == 200 and response.json() == {"result": reply}
    (event,) = [e for e in backend.events("command") if e["data"]["method"] == "attach_specimen"]
    assert event["run_id"] == run.json()["id"]
    assert event["data"]["result"] == reply


def test_changing_the_calibrated_geometry_is_for_admins(backend):
    backend.control_to("operator1")
    document = {**backend.settings(), "calibration": {"initial_lengths_m": [0.35, 0.35, 0.28, 0.28, 0.28, 0.28]}}
    refused = backend.request("PUT", "/api/settings", "operator1", json=document)
    assert refused.status_code == 403 and "calibration" in refused.json()["detail"], refused.text
    assert backend.bridge.calls == [] and backend.settings()["calibration"] is None
