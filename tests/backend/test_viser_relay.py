"""The 3D view's doors: the ``/viser/`` page and the ``/viser`` relay behind the login, viser's own port
behind the gate, and what a viewer's browser may send through.

The tests run the whole backend under uvicorn (its lifespan starts viser on
127.0.0.1) and talk to it as a browser would, over TCP; a refused handshake's
close code is read at the ASGI level through a TestClient on the same app.
What a browser receives is decoded as viser's client does (zstd-compressed
msgpack, :func:`received`), and what it sends is built with viser's own message
classes and encoded as the client encodes it (msgpack).
"""

from __future__ import annotations

import contextlib
import logging
import time

import httpx
import msgspec
import pytest
import viser
import zstandard
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from viser import _messages
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from api_fixtures import running_app, wait_until
from backend.api import socket_quota
from backend.api.body_limit import MAX_BODY_BYTES
from backend.core.security import hash_token
from backend.viser_view import routes
from backend.viser_view.routes import CLIENT_PAGE

PROTOCOL = f"viser-v{viser.__version__}"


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


def encoded(message: _messages.Message) -> bytes:
    """``message`` as viser's client sends it: one msgpack map with its ``type``."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def camera_message() -> bytes:
    """What viser's client sends first: its camera (viser counts a client from then on)."""
    return encoded(_messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.0, 1.0, -1.0), fov=1.0, near=0.01, far=100.0,
        image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, -1.0)))


def received(frame: bytes) -> list[dict]:
    """The messages in one viser → browser frame: [decompressed size, compressed size] (8 bytes
    each, little-endian), zstd-compressed msgpack ``{"messages": [...]}``, then raw buffers."""
    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + compressed], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


class Browser:
    """A viewer's socket to ``/viser``, and every message viser sent it, decoded."""

    def __init__(self, api, token: str):
        self.ws = connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], origin=api.server.base_url,
                          additional_headers={"Cookie": f"lbcb_session={token}"}, open_timeout=10,
                          ping_interval=None, max_size=None, close_timeout=1)   # a close behind unread frames
        self.messages: list[dict] = []

    def read(self, seconds: float) -> list[dict]:
        """What arrives within ``seconds`` (all of it kept in :attr:`messages`)."""
        new: list[dict] = []
        deadline = time.monotonic() + seconds
        with contextlib.suppress(TimeoutError):
            while (left := deadline - time.monotonic()) > 0:
                new.extend(received(self.ws.recv(timeout=left)))
        self.messages.extend(new)
        return new

    def read_until(self, predicate, seconds: float = 15.0) -> dict:
        """The first message (already here or arriving within ``seconds``) ``predicate`` takes."""
        found = next((m for m in self.messages if predicate(m)), None)
        deadline = seconds
        while found is None and deadline > 0:
            found = next((m for m in self.read(0.5) if predicate(m)), None)
            deadline -= 0.5
        assert found is not None, "viser did not send what the test waits for"
        return found

    def slider(self) -> str:
        """The uuid of the exaggeration slider in this browser's panel."""
        return self.read_until(lambda m: m["type"] == "GuiSliderMessage")["uuid"]

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def browsers(api):
    """Viewers' browsers, each with a session of its own, closed after the test."""
    opened: list[Browser] = []

    def open_one() -> Browser:
        browser = Browser(api, api.login("viewer1"))
        browser.ws.send(camera_message())
        opened.append(browser)
        return browser

    yield open_one
    for browser in opened:
        browser.close()
    wait_until(lambda: api.app.state.viser_view.viewers() == 0, 10.0, message="viser to see the viewers go")


# ---- the client page ---------------------------------------------------------------------------------
def test_the_client_page_needs_a_session(api):
    page = httpx.get(f"{api.server.base_url}/viser/", headers=_cookie(api), timeout=10)
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert page.content == CLIENT_PAGE.read_bytes() and len(page.content) > 100_000
    # only this page may be framed, and only by the backend's own pages
    assert page.headers["x-frame-options"] == "SAMEORIGIN"
    assert page.headers["content-security-policy"] == "frame-ancestors 'self'"
    assert httpx.get(f"{api.server.base_url}/api/health", timeout=10).headers["x-frame-options"] == "DENY"


def test_a_browser_without_a_session_is_sent_to_the_login(api):
    browser = {"Accept": "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8"}
    page = httpx.get(f"{api.server.base_url}/viser/", headers=browser, timeout=10)
    assert page.status_code == 303 and page.headers["location"] == "/#/view3d"
    assert "<script" not in page.text
    for api_client in ({"Accept": "application/json"}, {}):
        refused = httpx.get(f"{api.server.base_url}/viser/", headers=api_client, timeout=10)
        assert refused.status_code == 401 and "<script" not in refused.text


# ---- the websocket relay -------------------------------------------------------------------------------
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


def test_a_round_trip_through_the_relay_reaches_viser(api):
    view = api.app.state.viser_view
    with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], origin=api.server.base_url,
                 additional_headers=_cookie(api), open_timeout=10, ping_interval=None) as ws:
        assert ws.subprotocol == PROTOCOL                # echoed, or a browser drops the socket
        assert isinstance(ws.recv(timeout=10), bytes)    # the scene, from viser, through the relay
        ws.send(camera_message())                        # browser → viser: a viewer now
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


# ---- what a browser may send ---------------------------------------------------------------------------
def test_a_file_upload_never_reaches_viser(api, browsers):
    """An upload aimed at a GUI element (viser buffers its parts until the client goes)."""
    view = api.app.state.viser_view
    reached: list[str] = []
    for kind in (_messages.FileTransferStartUpload, _messages.FileTransferPart):
        view.server._websock_server.register_handler(kind, lambda _client, m: reached.append(type(m).__name__))
    browser = browsers()
    target = browser.slider()
    browser.ws.send(encoded(_messages.FileTransferStartUpload(
        source_component_uuid=target, transfer_uuid="t", filename="big.bin", mime_type="application/octet-stream",
        part_count=1_000_000, size_bytes=64 * 1024 * 1_000_000)))
    for part in range(20):
        browser.ws.send(encoded(_messages.FileTransferPart(source_component_uuid=target, transfer_uuid="t",
                                                           part_index=part, content=b"\0" * 60_000)))
    browser.ws.send(camera_message())                  # passed on after them: they had their turn
    wait_until(lambda: view.viewers() == 1, 10.0, message="viser to count the viewer")
    browser.read(1.0)
    assert reached == []
    assert view.server.gui._current_file_upload_states == {}


def test_a_viewer_cannot_change_what_another_viewer_sees(api, browsers, caplog):
    """A slider far out of its range, an attribute that is not a value, a valid value:
    none of them, aimed at another viewer's control (or a shared one), gets through."""
    caplog.set_level(logging.DEBUG)
    intruder, other = browsers(), browsers()
    target = other.slider()
    other.read(1.0)
    before = len(other.messages)
    for updates in ({"value": 100000.0}, {"removed": True}, {"label": "hacked"}, {"value": 50.0}):
        intruder.ws.send(encoded(_messages.GuiUpdateMessage(target, updates)))
    intruder.ws.send(camera_message())
    intruder.read(1.0)
    seen = [m for m in other.messages[before:] + other.read(1.0) if m["type"] == "GuiUpdateMessage"]
    assert seen == []
    late = browsers()                                   # a late joiner's slider starts where it always does
    slider = late.read_until(lambda m: m["type"] == "GuiSliderMessage")
    assert slider["value"] == 10.0 and not any(m["type"] == "GuiUpdateMessage" for m in late.read(0.5))
    assert "AssertionError" not in caplog.text


# ---- viser's own port ----------------------------------------------------------------------------------
def test_viser_own_port_lets_no_one_else_in(api):
    """A local process at 127.0.0.1:<viser port>: no page, no websocket without the backend's ticket,
    none from a browser page."""
    port = api.app.state.viser_view.port
    page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
    assert page.status_code in (403, 404) and "<script" not in page.text
    for headers, origin in (({}, None), ({"Authorization": "Bearer guessed"}, None),
                            ({}, f"http://127.0.0.1:{port}")):
        with pytest.raises(InvalidStatus) as refused:
            with connect(f"ws://127.0.0.1:{port}", subprotocols=[PROTOCOL], additional_headers=headers,
                         origin=origin, open_timeout=10):
                pass
        assert refused.value.response.status_code == 403
    assert api.app.state.viser_view.viewers() == 0


def test_a_browser_that_keeps_sending_refused_messages_is_closed(api, browsers):
    view = api.app.state.viser_view
    browser = browsers()
    before = sum(view.refused.values())
    with pytest.raises(ConnectionClosed) as closed:
        for _ in range(routes.REFUSALS_BURST + 10):
            browser.ws.send(b"\xc1")                    # not msgpack
        while True:
            browser.ws.recv(timeout=10)
    assert closed.value.rcvd.code == 1008 and "refused" in closed.value.rcvd.reason
    assert sum(view.refused.values()) - before >= routes.REFUSALS_BURST


def test_messages_above_the_rate_are_dropped(api, browsers, monkeypatch):
    # The burst is refilled almost never: what is dropped does not depend on how fast a
    # loaded machine sends (at the real 60/s, a sender slower than that dropped nothing).
    monkeypatch.setattr(routes, "BROWSER_MESSAGES_PER_S", 0.01)
    view = api.app.state.viser_view
    browser = browsers()
    before = view.refused["rate"]
    for _ in range(routes.BROWSER_MESSAGES_BURST + 30):
        browser.ws.send(camera_message())
    wait_until(lambda: view.refused["rate"] - before >= 10, 10.0, message="the relay to drop the excess")
    browser.read(0.5)                                   # still open: dropped, not refused


def test_the_viewer_over_the_cap_is_told_why(api):
    view = api.app.state.viser_view
    seats = [view.take_seat() for _ in range(view.max_viewers)]
    try:
        with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], additional_headers=_cookie(api),
                     open_timeout=10, ping_interval=None) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1013 and f"{view.max_viewers} viewers" in closed.value.rcvd.reason
    finally:
        for seat in seats:
            view.leave(seat)


def test_the_3d_view_takes_one_of_its_sessions_socket_slots(api):
    """A session whose sockets are all open gets no 3D view on top (1013, the reason), while
    another session still does."""
    quota, token = socket_quota.quota_of(api.app), api.login("viewer1")
    held = [quota.acquire(hash_token(token)) for _ in range(socket_quota.MAX_SOCKETS_PER_SESSION)]
    try:
        assert all(held)
        with connect(f"{api.server.ws_url}/viser", subprotocols=[PROTOCOL], open_timeout=10, ping_interval=None,
                     additional_headers={"Cookie": f"lbcb_session={token}"}) as ws:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1013 and "too many sockets" in closed.value.rcvd.reason
        other = Browser(api, api.login("viewer1"))
        other.ws.send(camera_message())
        other.slider()                                   # the other session's view works
        other.close()
    finally:
        for _ in held:
            quota.release(hash_token(token))
