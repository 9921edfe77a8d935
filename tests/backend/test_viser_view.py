"""The 3D view: viser behind the login, and a scene moved by poses and colours only.

The proxy tests run the whole backend under uvicorn (its lifespan starts viser
on 127.0.0.1) and talk to it as a browser would, over TCP; a refused handshake's
close code is read at the ASGI level through a TestClient on the same app. The
scene tests run a :class:`ViserView` of their own, fed with made-up snapshots.
"""

from __future__ import annotations

import threading

import httpx
import msgspec
import numpy as np
import pytest
import viser
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from viser import _messages
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.api.body_limit import MAX_BODY_BYTES
from backend.viser_view import colours, routes
from backend.viser_view.placement import platform_points, platform_transform
from backend.viser_view.routes import CLIENT_PAGE
from backend.viser_view.service import ViserView
from backend.viser_view.specimen_shape import column_axis
from control_worker.geometry import preset
from control_worker.simulation.config import SimulatedBoxConfig
from control_worker.worker.config import WorkerConfig

PROTOCOL = f"viser-v{viser.__version__}"
POSE_MESSAGES = {"SetPositionMessage", "SetOrientationMessage"}


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("viser") / "data", live=True) as api:
        yield api


@pytest.fixture(scope="module")
def asgi(api):
    """A TestClient on the served app, not entered: no second lifespan, only the ASGI view."""
    return TestClient(api.app)


def _cookie(api, who: str = "viewer1") -> dict:
    return {"Cookie": f"lbcb_session={api.tokens[who]}"}


def _camera_message() -> bytes:
    """What viser's client sends first: its camera (viser counts a client from then on)."""
    camera = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.0, 1.0, -1.0), fov=1.0, near=0.01, far=100.0,
        image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, -1.0))
    return msgspec.msgpack.encode(camera.as_serializable_dict())


# ---- the client page ---------------------------------------------------------------------------------
def test_the_client_page_needs_a_session(api):
    anonymous = httpx.get(f"{api.server.base_url}/viser/", timeout=10)
    assert anonymous.status_code == 401
    assert "<script" not in anonymous.text
    page = httpx.get(f"{api.server.base_url}/viser/", headers=_cookie(api), timeout=10)
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert page.content == CLIENT_PAGE.read_bytes() and len(page.content) > 100_000
    # only this page may be framed, and only by the backend's own pages
    assert page.headers["x-frame-options"] == "SAMEORIGIN"
    assert page.headers["content-security-policy"] == "frame-ancestors 'self'"
    assert httpx.get(f"{api.server.base_url}/api/health", timeout=10).headers["x-frame-options"] == "DENY"


# ---- the websocket proxy -------------------------------------------------------------------------------
def test_the_socket_is_refused_without_a_session(api, asgi):
    for query in ("", "?token=not-a-session"):
        with pytest.raises(WebSocketDisconnect) as closed:
            with asgi.websocket_connect("/viser" + query, subprotocols=[PROTOCOL]):
                pass                                    # accepted: the test fails
        assert closed.value.code == 1008
        with pytest.raises(InvalidStatus) as refused:
            with connect(f"{api.server.ws_url}/viser{query}", subprotocols=[PROTOCOL], open_timeout=10):
                pass
        assert refused.value.response.status_code == 403
    assert api.app.state.viser_view.viewers() == 0


def test_the_socket_is_refused_from_a_foreign_origin(api, asgi):
    with pytest.raises(WebSocketDisconnect) as closed:
        with asgi.websocket_connect("/viser", subprotocols=[PROTOCOL], headers={
                "origin": "http://evil.example", "cookie": _cookie(api)["Cookie"]}):
            pass
    assert closed.value.code == 1008
    with pytest.raises(InvalidStatus) as refused:
        with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], origin="http://evil.example",
                     additional_headers=_cookie(api), open_timeout=10):
            pass
    assert refused.value.response.status_code == 403


def test_a_client_of_another_viser_version_is_closed_by_viser(api):
    with connect(f"{api.server.ws_url}/viser", subprotocols=["viser-v0.0.1"], additional_headers=_cookie(api),
                 open_timeout=10, ping_interval=None) as ws:
        assert ws.subprotocol == "viser-v0.0.1"          # echoed: the client itself sees why it was closed
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=10)
    assert closed.value.rcvd.code == 1002


def test_a_round_trip_through_the_proxy_reaches_viser(api):
    view = api.app.state.viser_view
    with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], origin=api.server.base_url,
                 additional_headers=_cookie(api), open_timeout=10, ping_interval=None) as ws:
        assert ws.subprotocol == PROTOCOL                # echoed, or a browser drops the socket
        assert isinstance(ws.recv(timeout=10), bytes)    # the scene, from viser, through the proxy
        ws.send(_camera_message())                       # browser → viser: a viewer now
        wait_until(lambda: view.viewers() == 1, 10.0, message="viser to count the viewer")
        frames = [ws.recv(timeout=10) for _ in range(5)]      # the scene updates, viser → browser
        assert all(isinstance(frame, bytes) for frame in frames)
    wait_until(lambda: view.viewers() == 0, 10.0, message="viser to see the viewer go")


def test_an_open_socket_is_closed_when_its_session_ends(api, monkeypatch):
    monkeypatch.setattr(routes, "SESSION_CHECK_S", 0.2)
    token = api.login("viewer1")
    with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], open_timeout=10, ping_interval=None,
                 additional_headers={"Cookie": f"lbcb_session={token}"}) as ws:
        ws.recv(timeout=10)
        assert api.http.post("/api/auth/logout", headers={"Authorization": f"Bearer {token}"}).status_code == 200
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=30)                      # the session cache trusts a token for 10 s
    assert closed.value.rcvd.code == 1008


def test_a_browser_message_above_the_body_limit_closes_the_socket(api):
    with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], additional_headers=_cookie(api),
                 open_timeout=10, ping_interval=None, max_size=None) as ws:
        ws.send(b"\0" * (MAX_BODY_BYTES + 1))
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                ws.recv(timeout=10)
    assert closed.value.rcvd.code == 1009


# ---- the scene ---------------------------------------------------------------------------------------
def _snapshot(pose, target=None, strokes=None, forces=None) -> dict:
    """A telemetry snapshot of one box: rows of six, as the shared memory has them."""
    row = lambda values: np.array([values if values is not None else np.zeros(6)], dtype=float)  # noqa: E731
    return {"measured_displacement": row(pose), "cartesian_target": row(target if target is not None else pose),
            "stroke": row(strokes), "force": row(forces)}


class _Telemetry:
    """The latest snapshot, and how often it was read."""

    def __init__(self, snapshot: dict | None):
        self.snapshot, self.reads = snapshot, 0
        self.lock = threading.Lock()

    def __call__(self) -> dict | None:
        with self.lock:
            self.reads += 1
        return self.snapshot


@pytest.fixture
def view():
    config = WorkerConfig(control_point_m=(0.0, 0.0, 0.05))
    telemetry = _Telemetry(_snapshot(np.zeros(6)))
    scene_view = ViserView(0, lambda: config, telemetry, update_rate_hz=50.0)
    scene_view.start()
    scene_view.telemetry = telemetry
    yield scene_view
    scene_view.stop()


def _record_scene_messages(view, monkeypatch) -> list[str]:
    sent: list[str] = []
    original = view.server.scene._queue_scene_message

    def record(message):
        sent.append(type(message).__name__)
        original(message)

    monkeypatch.setattr(view.server.scene, "_queue_scene_message", record)
    return sent


def test_viser_binds_loopback_only(view):
    assert view.server.get_host() == "127.0.0.1"
    assert view.port > 0


def test_the_platform_follows_the_measured_pose_with_poses_and_colours_only(view, monkeypatch):
    sent = _record_scene_messages(view, monkeypatch)
    v0 = (0.0, 0.0, 0.05)
    for pose in ([0.004, -0.002, 0.001, 0.0, 0.01, -0.005], [-0.003, 0.002, 0.0, 0.004, 0.0, 0.002]):
        view.telemetry.snapshot = _snapshot(pose, strokes=[0.0, 0.0, 0.0, 0.024, 0.0, 0.0])
        assert view.refresh()
        position, wxyz = platform_transform(pose, v0)
        np.testing.assert_allclose(view.scene.platform.position, position, atol=1e-12)
        np.testing.assert_allclose(view.scene.platform.wxyz, wxyz, atol=1e-12)
        # each rod's end sits on its platform pin at that pose (Eq. 4.8)
        pins = platform_points(pose, v0, preset("fifth-scale-left").platform_pins_m)
        for j, rod in enumerate(view.scene.rods):
            axis = pins[j] - preset("fifth-scale-left").base_pins_m[j]
            end = rod.position + axis / np.linalg.norm(axis) * view.scene._rod_lengths[j] / 2
            np.testing.assert_allclose(end, pins[j], atol=1e-12)
    assert sent, "the updates sent nothing"
    # no node added, no mesh sent again: positions, orientations, and a colour that changed
    assert set(sent) <= POSE_MESSAGES | {"SceneNodeUpdateMessage"}, set(sent)
    colour_updates = sent.count("SceneNodeUpdateMessage")
    assert colour_updates == 1                           # Z1 near its stroke limit, once; the rest unchanged
    assert view.scene.barrels[3].color == tuple(colours.usage_colour(0.024 / 0.0254))


def test_the_ghost_shows_the_target_pose(view):
    target = [0.01, 0.0, 0.0, 0.0, 0.0, 0.02]
    view.telemetry.snapshot = _snapshot(np.zeros(6), target=target)
    view.refresh()
    np.testing.assert_allclose(view.scene.target.position, platform_transform(target, (0, 0, 0.05))[0])
    np.testing.assert_allclose(view.scene.platform.position, platform_transform(np.zeros(6), (0, 0, 0.05))[0])


def test_a_pose_that_is_not_a_number_leaves_the_platform_where_it_was(view):
    view.telemetry.snapshot = _snapshot([0.002, 0, 0, 0, 0, 0])
    view.refresh()
    before = view.scene.platform.position.copy()
    view.telemetry.snapshot = _snapshot([np.nan, 0, 0, 0, 0, 0])
    view.refresh()
    np.testing.assert_array_equal(view.scene.platform.position, before)


def test_nothing_is_read_or_sent_while_nobody_watches(view, monkeypatch):
    reads = view.telemetry.reads
    assert view.viewers() == 0
    threading.Event().wait(0.3)                          # 15 periods of the 50 Hz loop
    assert view.telemetry.reads == reads
    monkeypatch.setattr(view, "viewers", lambda: 1)      # somebody watches: the loop reads and updates
    wait_until(lambda: view.telemetry.reads > reads + 3, 10.0, message="the scene to be updated")


def test_the_scene_is_built_again_only_when_the_box_changes(view):
    scene = view.scene
    assert not view.rebuild_if_changed()
    full_scale = WorkerConfig(box=SimulatedBoxConfig(preset="full-scale-right"))
    view.config = lambda: full_scale
    assert view.rebuild_if_changed()
    assert view.scene is not scene and view.scene.layout.geometry.name == "full-scale-right"


def test_the_display_settings_are_checked(view):
    view.set_mode("force")
    view.set_exaggeration(25.0)
    assert view.scene.specimen_label.text == "specimen: lateral ×25"
    assert (view._colour_by.value, view._exaggeration_slider.value) == ("force usage", 25.0)   # the panel shows it
    for bad in (lambda: view.set_mode("pressure"), lambda: view.set_exaggeration(0.0),
                lambda: view.set_exaggeration(float("nan"))):
        with pytest.raises(ValueError):
            bad()
    assert (view.mode, view.exaggeration) == ("force", 25.0)


def test_a_port_out_of_range_is_refused():
    with pytest.raises(ValueError, match="port"):
        ViserView(70000, WorkerConfig, lambda: None)


# ---- colours and the specimen's shape ---------------------------------------------------------------
def test_colours_go_from_green_to_red_with_stroke_or_force_usage():
    geometry = preset("fifth-scale-left")
    strokes = geometry.stroke_limit_m * np.array([0.0, 0.5, 0.95, -0.95, 0.2, 0.0])
    forces = geometry.force_capacity_n * np.array([0.95, 0.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(colours.usage("stroke", geometry, strokes, forces), np.abs(strokes) /
                               geometry.stroke_limit_m)
    assert colours.usage("force", geometry, strokes, forces)[0] == pytest.approx(0.95)
    green, amber, red = colours.usage_colour(0.0), colours.usage_colour(0.5), colours.usage_colour(0.95)
    assert green[1] > green[0] and red[0] > red[1] and amber[0] > green[0]
    assert colours.usage_colour(float("nan")) == red
    assert colours.usage_colour(0.501) == colours.usage_colour(0.5)          # quantised: no flicker
    with pytest.raises(ValueError):
        colours.usage("pressure", geometry, strokes, forces)


def test_the_specimen_is_straight_at_rest_and_bent_by_the_lateral_displacement():
    v0, height = np.array([0.0, 0.0, 0.05]), 0.3
    rest = column_axis(np.zeros(6), v0, height, 10.0)
    np.testing.assert_allclose(rest[:, :2], 0.0)
    np.testing.assert_allclose(rest[0], v0 + (0, 0, height))
    np.testing.assert_allclose(rest[-1], v0)
    bent = column_axis([0.002, -0.001, 0.0005, 0.0, 0.0, 0.0], v0, height, 10.0)
    np.testing.assert_allclose(bent[0], rest[0])                               # the base is fixed
    np.testing.assert_allclose(bent[-1], v0 + (0.02, -0.01, 0.0005))          # lateral ×10, axial true
    assert np.all(np.diff(bent[:, 0]) >= 0)                                    # one way, double curvature
