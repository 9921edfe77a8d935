"""A viewer's browser fuzzing the ``/viser`` relay: nobody else's view changes, memory stays, e-stops stay fast.

From seed 0, :data:`MESSAGES` frames go to ``/viser`` from a viewer's session:
messages of every type viser's client can send (built with viser's own message
classes and encoded by its serializer, fields drawn from their type hints, uuids
often a real control's: the fuzzer's own, the other viewer's), random bytes,
text frames and frames above the relay's per-message cap. A socket the relay
closes (too many refusals) is opened again. Meanwhile another viewer watches
and an operator presses the e-stop every half second. Afterwards the other viewer's
panel and scene are what they were, the backend grew by less than
:data:`MAX_RSS_GROWTH_MIB`, and every e-stop answered (:data:`ESTOP_MEDIAN_MS`, :data:`ESTOP_MAX_MS`).
"""

from __future__ import annotations

import contextlib
import random
import statistics
import threading
import time
import typing

import httpx
import msgspec
import pytest
from viser import _messages
from viser.infra._messages import get_type_hints_cached, wire_field_names
from websockets.exceptions import ConnectionClosed

from api_fixtures import running_app, wait_until
from backend.viser_view import routes
from test_viser_relay import Browser, camera_message, encoded, received

SEED = 0
MESSAGES = 10_000
MAX_RSS_GROWTH_MIB = 50
# Every e-stop answered, the typical one within ESTOP_MEDIAN_MS and none later than
# ESTOP_MAX_MS: a relay that held the event loop would take seconds. The tail is loose
# because this runs beside other tests (in parallel); `lbcb-om bench --only estop`
# measures the latencies themselves.
ESTOP_MEDIAN_MS = 200
ESTOP_MAX_MS = 1000
# Every type viser's client sends (its WebsocketClientWorker, the sendMessage calls of its source).
CLIENT_TYPES = (
    _messages.ViewerCameraMessage, _messages.ScenePointerMessage, _messages.GuiUpdateMessage,
    _messages.GuiButtonHoldMessage, _messages.GuiFormSubmitMessage, _messages.GuiFormDirtyMessage,
    _messages.TransformControlsUpdateMessage, _messages.TransformControlsDragStartMessage,
    _messages.TransformControlsDragEndMessage, _messages.SceneNodeClickMessage, _messages.SceneNodeDragMessage,
    _messages.SceneNodeUpdateMessage, _messages.GetRenderResponseMessage, _messages.FileTransferStartUpload,
    _messages.FileTransferPart, _messages.ShareUrlRequest, _messages.ShareUrlDisconnect,
    _messages.CommandTriggerMessage, _messages.LocalStorageGetItemResponseMessage)
# What a panel or scene is made of, as a browser sees it (not the poses and colours the telemetry moves).
GUI_AND_NODES = ("Gui", "RemoveSceneNodeMessage", "ResetGuiMessage", "RunJavascriptMessage", "Notification",
                 "FileTransfer", "ThemeConfigurationMessage", "SetCamera")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("viser-fuzz") / "data", live=True) as api:
        yield api


class Fuzzer:
    """Random browser frames from ``seed``; ``uuids`` are real controls to aim at."""

    def __init__(self, seed: int, uuids: list[str]):
        self.random, self.uuids = random.Random(seed), uuids

    def frame(self) -> bytes | str:
        roll = self.random.random()
        if roll < 0.06:
            return self._bytes(self.random.randrange(5000))
        if roll < 0.09:
            return self._bytes(self.random.randrange(5000, 60_000))           # above the relay's cap
        if roll < 0.11:
            return "".join(self.random.choice("{}[]\":,abc0") for _ in range(self.random.randrange(200)))
        kind = self.random.choice(CLIENT_TYPES)
        hints = get_type_hints_cached(kind)
        fields = {name: self.value(hints[name]) for name in wire_field_names(kind)}
        if kind is _messages.GuiUpdateMessage and self.random.random() < 0.7:
            fields["updates"] = {"value": self.random.choice([1.0, 50.0, 100.0, 1e5, -3, "force usage", None])}
        try:
            return encoded(kind(**fields))                 # viser's own class and serializer
        except (TypeError, ValueError, AttributeError, OverflowError):          # a field not of its type
            return msgspec.msgpack.encode({"type": kind.__name__, **fields})

    def _bytes(self, size: int) -> bytes:
        return self.random.randbytes(size)

    def value(self, hint):
        """A value of type ``hint`` (now and then one that is not)."""
        r = self.random
        if r.random() < 0.05:
            return r.choice([None, "x", -1, 1e308, [], {}, True])
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is float:
            return r.choice([r.uniform(-10, 10), 0.0, 1e9, -1e-9, float("nan"), float("inf")])
        if hint is int:
            return r.choice([r.randrange(-5, 2000), 0, 2**40])
        if hint is str:
            return r.choice(self.uuids) if self.uuids and r.random() < 0.6 else r.choice(["", "/platform", "x" * 40])
        if hint is bool:
            return r.random() < 0.5
        if hint is bytes:
            return r.randbytes(r.randrange(3000))
        if origin is typing.Literal:
            return r.choice(args)
        if origin is typing.Union:
            return self.value(r.choice(args)) if type(None) not in args or r.random() < 0.7 else None
        if origin is tuple:
            items = args[:1] * r.randrange(4) if len(args) == 2 and args[1] is Ellipsis else args
            if r.random() < 0.1:
                items = items[:-1]                          # one short
            return tuple(self.value(item) for item in items)
        if origin is dict:
            key = r.choice(["value", "removed", "label", "visible", "color", "min", "__class__"])
            return {key: self.value(r.choice([float, str, bool, int]))}
        return None


def _gui_and_nodes(messages: list[dict]) -> dict:
    """What a browser's panel and scene hold after ``messages``: each GUI element or node by its
    id, as its last creation, update or removal left it."""
    state: dict = {}
    for message in messages:
        kind = message["type"]
        key = message.get("uuid") or message.get("name")
        if kind.startswith(GUI_AND_NODES) or (kind.endswith("Message") and "props" in message):
            state.setdefault(key, []).append(msgspec.msgpack.encode(message))
    return state


def _rss_mib() -> float:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmRSS")) / 1024


@pytest.mark.filterwarnings("ignore:\\[viser\\].*does not match annotation")
def test_a_fuzzing_viewer_changes_nothing_anybody_else_sees(api, monkeypatch):
    # Without the rate cap a few thousand frames take seconds, not a minute (the cap has its own test);
    # the refusal budget stays finite, so the relay closes the fuzzer now and then.
    monkeypatch.setattr(routes, "BROWSER_MESSAGES_PER_S", 1e6)
    monkeypatch.setattr(routes, "BROWSER_MESSAGES_BURST", 1e6)
    monkeypatch.setattr(routes, "REFUSALS_BURST", 500)
    view = api.app.state.viser_view
    watcher = Browser(api, api.login("viewer1"))
    watcher.ws.send(camera_message())
    watcher_uuids = [watcher.slider(), watcher.read_until(lambda m: m["type"] == "GuiDropdownMessage")["uuid"]]
    wait_until(lambda: view.viewers() == 1, 10.0, message="viser to count the watcher")
    watcher_display = next(iter(view._displays.values()))
    watcher.read(1.0)
    seen_before, heard_before = _gui_and_nodes(watcher.messages), len(watcher.messages)

    token = api.login("viewer1")
    fuzz_socket = Browser(api, token)
    rss_before = _rss_mib()
    estops: list[float] = []
    done = threading.Event()

    def press_estop() -> None:
        with httpx.Client(base_url=api.server.base_url, headers=api.h("operator1"), timeout=10) as operator:
            assert operator.post("/api/commands/estop").status_code == 200      # the first, not timed
            while not done.wait(0.5):
                started = time.perf_counter()
                assert operator.post("/api/commands/estop").status_code == 200
                estops.append((time.perf_counter() - started) * 1e3)

    def keep_reading(browser: Browser) -> None:
        """The fuzzer's socket read, its own controls' uuids added to the fuzzer's aims."""
        with contextlib.suppress(ConnectionClosed):
            while True:
                fuzzer.uuids.extend(m["uuid"] for m in received(browser.ws.recv())
                                    if m["type"] in ("GuiSliderMessage", "GuiDropdownMessage"))

    fuzzer = Fuzzer(SEED, list(watcher_uuids))
    presser = threading.Thread(target=press_estop, daemon=True)
    presser.start()
    reader = threading.Thread(target=keep_reading, args=(fuzz_socket,), daemon=True)
    reader.start()
    started, reopened = time.monotonic(), 0
    try:
        fuzz_socket.ws.send(camera_message())
        for _ in range(MESSAGES):
            try:
                fuzz_socket.ws.send(fuzzer.frame())
            except (ConnectionClosed, OSError):             # the relay had enough of it: a new socket
                reader.join(10.0)
                fuzz_socket = Browser(api, token)
                reader = threading.Thread(target=keep_reading, args=(fuzz_socket,), daemon=True)
                reader.start()
                fuzz_socket.ws.send(camera_message())          # a viewer again, with controls of its own
                reopened += 1
            if fuzzer.random.random() < 0.01:
                watcher.read(0.0)                           # the watcher keeps reading too
    finally:
        done.set()
        presser.join(15.0)
        fuzz_socket.close()
    elapsed = time.monotonic() - started
    watcher.read(1.5)
    rss_growth = _rss_mib() - rss_before
    print(f"\n{MESSAGES} frames in {elapsed:.1f} s, the socket reopened {reopened} times, refused "
          f"{dict(view.refused)}; RSS +{rss_growth:.1f} MiB; e-stops {len(estops)}: median "
          f"{statistics.median(estops):.0f} ms, max {max(estops):.0f} ms ({[round(t) for t in estops]})")

    assert _gui_and_nodes(watcher.messages) == seen_before          # its panel and scene as they were
    assert not any(m["type"] == "GuiUpdateMessage" for m in watcher.messages[heard_before:])
    assert (watcher_display.mode, watcher_display.exaggeration) == ("stroke", 10.0)
    assert view.server.gui._current_file_upload_states == {}
    assert rss_growth < MAX_RSS_GROWTH_MIB
    assert estops and statistics.median(estops) < ESTOP_MEDIAN_MS and max(estops) < ESTOP_MAX_MS, estops
    watcher.close()
