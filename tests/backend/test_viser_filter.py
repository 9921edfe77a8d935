"""What the ``/viser`` relay passes on from a browser (:mod:`backend.viser_view.message_filter`) and
its rate caps (:mod:`backend.viser_view.rate_cap`), without a server."""

from __future__ import annotations

import msgspec
import pytest
from viser import _messages

from backend.viser_view.message_filter import MAX_MESSAGE_BYTES, Control, Refused, screen
from backend.viser_view.rate_cap import TokenBucket
from test_viser_relay import camera_message, encoded

SLIDER, DROPDOWN = "slider-uuid", "dropdown-uuid"
CONTROLS = {SLIDER: Control(minimum=1.0, maximum=100.0), DROPDOWN: Control(options=("stroke usage", "force usage"))}


def _screen(data):
    return screen(data, CONTROLS.get)


def _refusal(data) -> str:
    with pytest.raises(Refused) as refused:
        _screen(data)
    return refused.value.reason


def _camera(**changes) -> bytes:
    fields = msgspec.msgpack.decode(camera_message())
    fields.update(changes)
    return msgspec.msgpack.encode(fields)


def test_a_camera_is_passed_on_as_viser_encodes_it():
    passed = _screen(camera_message())
    assert _messages.Message.deserialize(passed) == _messages.Message.deserialize(camera_message())
    # integers where floats go (JavaScript has one number type) are floats again
    assert msgspec.msgpack.decode(_screen(_camera(fov=1, position=[1, 2, 3])))["position"] == [1.0, 2.0, 3.0]


@pytest.mark.parametrize("changes", [
    {"fov": float("nan")}, {"position": [1.0, 2.0]}, {"wxyz": [1.0, 0.0, 0.0, float("inf")]},
    {"near": 0.0}, {"far": 0.001}, {"image_height": 0}, {"image_width": 10**9}, {"image_width": 1.5},
    {"look_at": "here"}, {"up_direction": [True, False, True]}, {"extra": 1}])
def test_a_camera_out_of_shape_is_refused(changes):
    assert _refusal(_camera(**changes)) in ("camera", "fields")


def test_a_display_control_takes_a_valid_value_only():
    for uuid, value in ((SLIDER, 1), (SLIDER, 100.0), (DROPDOWN, "force usage")):
        passed = msgspec.msgpack.decode(_screen(encoded(_messages.GuiUpdateMessage(uuid, {"value": value}))))
        assert passed == {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
    for uuid, updates, reason in (
            (SLIDER, {"value": 100000.0}, "range"), (SLIDER, {"value": 0.5}, "range"),
            (SLIDER, {"value": float("nan")}, "value"), (SLIDER, {"value": "50"}, "value"),
            (SLIDER, {"value": True}, "value"), (DROPDOWN, {"value": "pressure usage"}, "option"),
            (SLIDER, {"removed": True}, "attribute"), (SLIDER, {"value": 5.0, "label": "x"}, "attribute"),
            (SLIDER, {}, "attribute"), ("another-clients-uuid", {"value": 5.0}, "not its control")):
        assert _refusal(encoded(_messages.GuiUpdateMessage(uuid, updates))) == reason, (uuid, updates)


def test_everything_else_is_refused():
    upload = _messages.FileTransferStartUpload(source_component_uuid=SLIDER, transfer_uuid="t", filename="f",
                                               mime_type="application/octet-stream", part_count=9, size_bytes=9)
    assert _refusal(encoded(upload)) == "type"
    assert _refusal(encoded(_messages.ShareUrlRequest())) == "type"
    assert _refusal(None) == "text"
    assert _refusal(b"\xc1") == "undecodable"                       # not msgpack
    assert _refusal(msgspec.msgpack.encode([1, 2])) == "undecodable"
    assert _refusal(msgspec.msgpack.encode({"no": "type"})) == "type"
    assert _refusal(b"\x91" * 3000) == "undecodable"                 # nested arrays, cut short
    assert _refusal(camera_message() + b"\0" * MAX_MESSAGE_BYTES) == "size"
    assert _refusal(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": 5, "updates": {}})) == "fields"


def test_a_token_bucket_holds_its_rate():
    now = [0.0]
    bucket = TokenBucket(rate=10.0, burst=5.0, clock=lambda: now[0])
    assert [bucket.take() for _ in range(6)] == [True] * 5 + [False]   # the burst, then nothing
    now[0] += 0.25                                                      # 2.5 tokens back
    assert [bucket.take() for _ in range(3)] == [True, True, False]
    now[0] += 10.0
    assert bucket.wait_for(5.0) == 0.0                                  # full again (capped at the burst)
    assert bucket.wait_for(3.0) == pytest.approx(0.3)                   # 3 in debt: 0.3 s at 10/s
    with pytest.raises(ValueError):
        TokenBucket(rate=0.0, burst=1.0)
