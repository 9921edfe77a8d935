"""The websockets: telemetry subscriptions, JSON-RPC commands, and a client too slow to keep up.

The app runs under a real uvicorn server (lifespan, worker and plant included)
and the clients are ``websockets`` connections over TCP, as a browser's would
be: only a real socket can stop reading and push back on the server. The close
codes the app itself chooses for a refused handshake are checked at the ASGI
level through a TestClient on the same app (over the network uvicorn turns a
close before accept into an HTTP 403).

Timing: rates are measured on the worker's clock (the samples' ``time``) over a
fixed number of messages, not by counting what arrives in a wall-clock window.
The two tests whose property is a figure (a subscription's rate; the fast
client's rate and latency beside a stalled one) run twice: at the target, marked
``timing`` (``make test`` runs those in a step of their own), and with bounds a
loaded 2-core machine meets, in the main run.
"""

from __future__ import annotations

import json
import socket
import time
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.runtime import telemetry

ALL_SIGNALS = sorted(telemetry.SIGNAL_NAMES)
PARSE_ERROR, INVALID_REQUEST, METHOD_NOT_FOUND, INVALID_PARAMS = -32700, -32600, -32601, -32602
FORBIDDEN, NOT_IN_CONTROL, WORKER_REFUSED, SESSION_ENDED = -32001, -32002, -32003, -32005


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    # the real-time clock: the rates are checked against the worker's own time
    with running_app(tmp_path_factory.mktemp("api-ws") / "data", live=True, worker_clock="realtime") as api:
        yield api


@pytest.fixture(scope="module")
def asgi(api):
    """A TestClient on the served app, not entered: no second lifespan, only the ASGI view."""
    return TestClient(api.app)


def _open(api, path: str, who: str | None = "admin", **kwargs):
    url = f"{api.server.ws_url}{path}" + (f"?token={api.tokens[who]}" if who else "")
    return connect(url, open_timeout=10, close_timeout=5, ping_interval=None, **kwargs)


def _recv(ws, timeout: float = 10.0) -> dict:
    return json.loads(ws.recv(timeout=timeout))


def _subscribe(ws, signals, rate_hz: float, history_s: float = 1.0) -> dict:
    ws.send(json.dumps({"signals": signals, "rate_hz": rate_hz, "history_s": history_s}))
    return _recv(ws)


def _rpc(ws, method, params=None, request_id=1) -> dict:
    message = {"jsonrpc": "2.0", "id": request_id, "method": method}
    if params is not None:
        message["params"] = params
    ws.send(json.dumps(message))
    reply = _recv(ws, 20.0)
    assert reply["jsonrpc"] == "2.0" and reply["id"] == request_id, reply
    return reply


def _close_code(ws, timeout: float = 10.0) -> int:
    """Read until the server closes; the close code it sent."""
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ws.recv(timeout=max(0.1, deadline - time.monotonic()))
    except ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd is not None else 1006
    except TimeoutError:
        pass
    raise AssertionError(f"the server did not close within {timeout} s")


def _rate_hz(times: list[float]) -> float:
    """Messages per second of worker time over a run of sample times."""
    assert len(times) >= 3 and times[-1] > times[0], times
    return (len(times) - 1) / (times[-1] - times[0])


# ---- telemetry --------------------------------------------------------------------------------------
# The share of a subscription's rate it must reach. A loaded machine delays the hub's reads;
# it cannot make them early, so the upper bound (1.25x: the ends of the run) holds in both.
RATE_SHARE_TARGET, RATE_SHARE_LOADED = 0.75, 0.2


@pytest.mark.parametrize("least", [RATE_SHARE_LOADED, pytest.param(RATE_SHARE_TARGET, marks=pytest.mark.timing)],
                         ids=["loaded-bound", "target"])
def test_telemetry_history_first_then_samples_at_the_rate(api, least):
    api.wait_status(lambda s: s["time"] > 2.5, 10.0, "the ring to hold 2.5 s")
    with _open(api, "/ws/telemetry", "viewer1") as slow_rate, _open(api, "/ws/telemetry", "viewer1") as ws:
        history = _subscribe(ws, ["time", "stroke", "phase"], 20.0, history_s=2.0)
        assert history["type"] == "history" and history["signals"] == ["time", "stroke", "phase"]
        times = history["values"]["time"]
        assert 400 < len(times) <= telemetry.HISTORY_MAX_POINTS and times == sorted(times)
        assert 1.5 < times[-1] - times[0] < 3.0, times[-1] - times[0]    # ~2 s of the 1 kHz ring (rows = s / period)
        assert len(history["values"]["stroke"]) == len(times) and len(history["values"]["stroke"][0]) == 6
        assert _subscribe(slow_rate, ["time"], 5.0, history_s=0.0)["type"] == "history"

        samples, five_hz = [], []
        for _ in range(40):                             # ~2 s at 20 Hz
            message = _recv(ws, 10.0)
            assert message["type"] == "sample" and set(message["values"]) == {"time", "stroke", "phase"}
            samples.append(message["values"])
        while True:                                     # what the 5 Hz subscriber got meanwhile
            try:
                message = _recv(slow_rate, 0.1)
            except TimeoutError:
                break
            assert message["type"] == "sample" and set(message["values"]) == {"time"}
            five_hz.append(message["values"]["time"])
        fast_hz = _rate_hz([s["time"] for s in samples])
        assert least * 20.0 <= fast_hz <= 1.25 * 20.0, fast_hz
        slow_hz = _rate_hz(five_hz)                     # 5 Hz, on the same hub
        assert least * 5.0 <= slow_hz <= 1.25 * 5.0, (slow_hz, five_hz)
        sample_times = [s["time"] for s in samples]
        assert sample_times == sorted(sample_times) and sample_times[0] >= times[-1]
        assert all(len(s["stroke"]) == 6 and isinstance(s["phase"], int) for s in samples)


@pytest.mark.parametrize("request_text, mentions", [
    (json.dumps({"signals": ["time", "nope"], "rate_hz": 10}), "nope"),
    (json.dumps({"signals": ["time"], "rate_hz": 500}), "rate"),
    (json.dumps({"signals": ["time"], "rate_hz": 10, "history_s": "long"}), "long"),
    ("this is not JSON", ""),
])
def test_telemetry_bad_subscription_gets_an_error_then_close(api, request_text, mentions):
    with _open(api, "/ws/telemetry", "viewer1") as ws:
        ws.send(request_text)
        error = _recv(ws)
        assert error["type"] == "error" and mentions in error["message"], error
        assert _close_code(ws) == 1003
    assert not [s for s in api.app.state.telemetry.subscribers if "nope" in s.signals]


@pytest.mark.parametrize("history", ["-3", "NaN"])
def test_telemetry_bad_history_length_gets_an_error_then_close(api, history):
    with _open(api, "/ws/telemetry", "viewer1") as ws:
        ws.send('{"signals": ["time"], "rate_hz": 10, "history_s": %s}' % history)
        first = _recv(ws)
        assert first["type"] == "error", first
        assert _close_code(ws) == 1003


def test_telemetry_without_a_session_is_refused(api, asgi):
    for query in ("", "?token=not-a-session"):
        # the app closes the handshake with 1008 (policy violation) ...
        with pytest.raises(WebSocketDisconnect) as closed:
            with asgi.websocket_connect("/ws/telemetry" + query):
                pass                                    # accepted: no exception, the test fails
        assert closed.value.code == 1008
        # ... which a network client sees as a refused upgrade
        with pytest.raises(InvalidStatus) as refused:
            with connect(f"{api.server.ws_url}/ws/telemetry{query}", open_timeout=10):
                pass
        assert refused.value.response.status_code == 403


@pytest.mark.parametrize("path", ["/ws/telemetry", "/ws/commands"])
def test_a_foreign_origin_is_refused(api, asgi, path):
    token = api.tokens["admin"]
    with pytest.raises(WebSocketDisconnect) as closed:
        with asgi.websocket_connect(f"{path}?token={token}", headers={"origin": "http://evil.example"}):
            pass
    assert closed.value.code == 1008
    with pytest.raises(InvalidStatus) as refused:
        with connect(f"{api.server.ws_url}{path}?token={token}", origin="http://evil.example", open_timeout=10):
            pass
    assert refused.value.response.status_code == 403
    # the server's own origin (a page it served) is fine
    with _open(api, path, "admin", origin=api.server.base_url) as ws:
        if path == "/ws/commands":
            assert "result" in _rpc(ws, "status")
        else:
            assert _subscribe(ws, ["time"], 10.0)["type"] == "history"


def test_telemetry_session_cookie_or_header_authenticates(api):
    cookie = {"Cookie": f"lbcb_session={api.tokens['viewer1']}"}
    bearer = {"Authorization": f"Bearer {api.tokens['viewer1']}"}
    for headers in (cookie, bearer):
        with connect(f"{api.server.ws_url}/ws/telemetry", additional_headers=headers, open_timeout=10,
                     ping_interval=None) as ws:
            assert _subscribe(ws, ["time"], 10.0)["type"] == "history"
            assert _recv(ws)["type"] == "sample"


# ---- JSON-RPC commands -------------------------------------------------------------------------------
def test_rpc_status(api):
    with _open(api, "/ws/commands", "viewer1") as ws:
        reply = _rpc(ws, "status", request_id="abc")
        assert {"phase", "pressure", "balanced", "journal"} <= set(reply["result"])
        assert "error" not in reply
        assert _rpc(ws, "status", {}, request_id=7)["result"]["phase"] == reply["result"]["phase"]


def test_rpc_errors_and_the_socket_lives_on(api):
    api.give_control("admin")
    with _open(api, "/ws/commands", "admin") as ws:
        assert _rpc(ws, "no_such_method")["error"]["code"] == METHOD_NOT_FOUND
        assert _rpc(ws, "shutdown")["error"]["code"] == METHOD_NOT_FOUND         # worker-internal
        ws.send("{not json")
        reply = _recv(ws)
        assert reply["error"]["code"] == PARSE_ERROR and reply["id"] is None
        ws.send(json.dumps({"id": 5, "method": "status"}))                      # no "jsonrpc": "2.0"
        reply = _recv(ws)
        assert reply["error"]["code"] == INVALID_REQUEST and reply["id"] == 5
        ws.send(json.dumps({"jsonrpc": "2.0", "id": 6, "method": 42}))
        assert _recv(ws)["error"]["code"] == INVALID_REQUEST
        assert _rpc(ws, "status", [1, 2], request_id=8)["error"]["code"] == INVALID_PARAMS
        # invalid parameters, checked by the worker's models
        assert _rpc(ws, "pressure", {"state": "very-high"})["error"]["code"] == INVALID_PARAMS
        assert _rpc(ws, "jog", {"actuator": "X1"})["error"]["code"] == INVALID_PARAMS
        # a worker refusal: pressure before the auto-balance
        assert "result" in _rpc(ws, "pressure", {"state": "off"})               # clears the balance
        refused = _rpc(ws, "pressure", {"state": "high"})
        assert refused["error"]["code"] == WORKER_REFUSED and "auto-balance" in refused["error"]["message"]
        status = _rpc(ws, "status")["result"]
        assert status["pressure"] == "off" and status["balanced"] is False
    commands = api.get("/api/events", params={"kind": "command"}).json()
    assert commands[0]["message"] == "admin: pressure → off" and commands[0]["data"]["params"] == {"state": "off"}


def test_rpc_roles_and_control(api):
    api.give_control("admin")
    with _open(api, "/ws/commands", "viewer1") as viewer, _open(api, "/ws/commands", "operator2") as operator:
        for method in ("auto_balance", "estop", "cancel"):
            assert _rpc(viewer, method)["error"]["code"] == FORBIDDEN, method
        for method, params in (("auto_balance", None), ("pressure", {"state": "low"}), ("cancel", None),
                               ("step", {"target": [0.0] * 6})):
            reply = _rpc(operator, method, params)
            assert reply["error"]["code"] == NOT_IN_CONTROL, (method, reply)
        assert api.status()["phase"] == "idle"


def test_rpc_estop_by_an_operator_without_control(api):
    state = api.ready("admin")
    assert state["pressure"] == "high"
    with _open(api, "/ws/commands", "operator2") as ws:
        assert _rpc(ws, "estop")["result"] == {"estop": True}
        stopped = api.wait_status(lambda s: s["phase"] == "e-stop", 5.0, "the e-stop")
        assert stopped["pressure"] == "off"
        assert _rpc(ws, "fault_reset")["error"]["code"] == NOT_IN_CONTROL
    # the audit follows the e-stop (best-effort, after the worker has it)
    wait_until(lambda: api.get("/api/events", params={"kind": "command"}).json()[0]["message"]
               == "operator2: estop", 5.0, message="the e-stop's audit event")
    api.command("fault_reset", "admin")
    assert api.status()["phase"] == "idle"


def test_a_disabled_users_open_socket_stops_working(api):
    created = api.post("/api/users", json={"username": "ws-operator", "password": "ws-operator-password",
                                           "role": "operator"})
    assert created.status_code == 201, created.text
    token = api.login("ws-operator", "ws-operator-password")
    api.nobody_in_control()
    assert api.http.post("/api/control/claim", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    try:
        with connect(f"{api.server.ws_url}/ws/commands?token={token}", open_timeout=10, ping_interval=None) as ws:
            assert "result" in _rpc(ws, "status")
            assert api.patch("/api/users/ws-operator", json={"disabled": True}).status_code == 200
            assert api.http.get("/api/auth/me", headers={"Authorization": f"Bearer {token}"}).status_code == 401
            try:
                reply = _rpc(ws, "cancel", request_id=2)            # a command that needs control
            except ConnectionClosed:
                return                                              # closed: fine
            assert "error" in reply and reply["error"]["code"] in (SESSION_ENDED, FORBIDDEN, NOT_IN_CONTROL), reply
    finally:
        api.give_control("admin")


def test_rpc_params_named_like_the_bridge_arguments(api):
    with _open(api, "/ws/commands", "viewer1") as ws:
        try:
            reply = _rpc(ws, "status", {"method": "x"})
        except ConnectionClosed:
            pytest.fail("the socket was dropped")
        assert reply["error"]["code"] == INVALID_PARAMS, reply


# ---- a client that stops reading ----------------------------------------------------------------------
def _subscription(hub, signals: tuple[str, ...]):
    for _ in range(10):
        try:
            return next((s for s in list(hub.subscribers) if s.signals == signals), None)
        except RuntimeError:                # the set changed while copied (another thread): again
            continue
    return None


@dataclass(frozen=True)
class FastClientBounds:
    """What the fast client must still get while the slow one stalls."""

    least_rate_hz: float          # of the 50 Hz asked
    p95_latency_s: float          # from the worker's wall_time stamp to arrival
    most_coalesced: int           # of its own messages, over the whole test


FAST_TARGET = FastClientBounds(least_rate_hz=40.0, p95_latency_s=0.25, most_coalesced=2)
FAST_LOADED = FastClientBounds(least_rate_hz=10.0, p95_latency_s=2.5, most_coalesced=20)   # 4-10x


@pytest.mark.parametrize("bounds", [FAST_LOADED, pytest.param(FAST_TARGET, marks=pytest.mark.timing)],
                         ids=["loaded-bound", "target"])
def test_a_client_that_never_reads_does_not_slow_the_others(api, bounds):
    hub = api.app.state.telemetry
    fast_signals = ("time", "wall_time")
    # The stall must reach the server soon: a small receive window and segments, no
    # compression (the JSON deflates ~5x), a one-frame client queue. Then the
    # server's socket and transport buffers (~200 kB) fill in a few seconds.
    raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)          # before connect: the window
    raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_MAXSEG, 536)
    raw.settimeout(10)
    raw.connect(("127.0.0.1", api.server.port))
    with connect(f"{api.server.ws_url}/ws/telemetry?token={api.tokens['viewer1']}", sock=raw, max_queue=1,
                 compression=None, open_timeout=10, close_timeout=2, ping_interval=None) as slow, \
            _open(api, "/ws/telemetry", "viewer1") as fast:
        assert _subscribe(fast, list(fast_signals), 50.0, history_s=0.0)["type"] == "history"
        slow.send(json.dumps({"signals": ALL_SIGNALS, "rate_hz": 50.0, "history_s": 0.0}))   # and never read
        slow_sub = wait_until(lambda: _subscription(hub, tuple(ALL_SIGNALS)), 5.0, message="the slow subscription")
        fast_sub = _subscription(hub, fast_signals)
        assert fast_sub is not None

        received: list[tuple[float, float]] = []       # (monotonic arrival, latency s)

        def read_fast_until(predicate, timeout_s: float) -> None:
            deadline = time.monotonic() + timeout_s
            while not predicate():
                assert time.monotonic() < deadline, f"timed out; slow: coalesced {slow_sub.coalesced}, " \
                    f"dropped {slow_sub.dropped}; fast messages {len(received)}"
                message = _recv(fast, 2.0)
                assert message["type"] == "sample"
                received.append((time.monotonic(), time.time() - message["values"]["wall_time"]))

        # the slow client's queue fills and is coalesced ...
        read_fast_until(lambda: slow_sub.coalesced > 0, 20.0)
        stalled_at = time.monotonic()
        # ... while the fast one keeps its rate and its latency
        read_fast_until(lambda: time.monotonic() - stalled_at > 2.0, 20.0)
        window = [r for r in received if r[0] >= stalled_at]
        rate = len(window) / (window[-1][0] - stalled_at)
        assert rate >= bounds.least_rate_hz, f"the fast client got {rate:.1f} Hz of 50 while the slow one stalled"
        latencies = sorted(lat for _, lat in window)
        assert latencies[int(0.95 * len(latencies))] < bounds.p95_latency_s, latencies[-5:]
        assert slow_sub.coalesced > 0 and fast_sub.coalesced <= bounds.most_coalesced, \
            (slow_sub.coalesced, fast_sub.coalesced)
        # staying behind for DROP_AFTER messages (200: 4 s at 50 Hz) unsubscribes it; the fast one goes on
        read_fast_until(lambda: slow_sub.dropped, 60.0)
        assert slow_sub not in hub.subscribers and fast_sub in hub.subscribers
        before = len(received)
        read_fast_until(lambda: len(received) >= before + 25, 20.0)
        # once it reads again it gets what was queued, then the close: 1013, try again later
        assert _close_code(slow, 20.0) == 1013
        assert fast_sub.coalesced <= bounds.most_coalesced


def test_a_client_that_reads_nothing_at_all_is_closed_and_its_handler_ends(api, monkeypatch):
    from backend.api import websockets as ws_module

    monkeypatch.setattr(ws_module, "SEND_TIMEOUT_S", 1.0)
    hub = api.app.state.telemetry
    raw = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    raw.setsockopt(socket.IPPROTO_TCP, socket.TCP_MAXSEG, 536)
    raw.settimeout(10)
    raw.connect(("127.0.0.1", api.server.port))
    with connect(f"{api.server.ws_url}/ws/telemetry?token={api.tokens['viewer1']}", sock=raw, max_queue=1,
                 compression=None, open_timeout=10, close_timeout=2, ping_interval=None) as stuck:
        stuck.send(json.dumps({"signals": ALL_SIGNALS, "rate_hz": 50.0, "history_s": 0.0}))
        subscription = wait_until(lambda: _subscription(hub, tuple(ALL_SIGNALS)), 5.0,
                                  message="the subscription")
        # the send blocks once the buffers are full; a second later the handler gives up
        wait_until(lambda: subscription not in hub.subscribers, 30.0, message="the handler to end")
        assert not subscription.dropped            # it ended by the send timeout, before the drop
        # the connection is gone: with the 1013 close if it still fitted in the
        # buffers, else aborted (1006)
        assert _close_code(stuck, 20.0) in (1013, 1006)
