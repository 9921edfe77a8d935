"""Which browser messages the ``/viser`` relay passes on to viser: the few a viewer needs, checked.

viser's client sends each message as one binary websocket frame, a msgpack map
with a ``type`` (a class name of ``viser._messages``) and the class's fields.
Of the types it can send, a viewer needs two:

- ``ViewerCameraMessage``: the browser's camera (viser counts a client from its
  first one, and the client sends one whenever the view moves); every field
  checked (finite numbers, the right lengths, a sane image size);
- ``GuiUpdateMessage``: a change of one of the sending client's own display
  controls (:mod:`backend.viser_view.client_display`), ``{"value": v}`` only,
  with ``v`` in the slider's range or among the dropdown's options.

Everything else is refused: file uploads (viser buffers their parts in memory
until the client goes), other GUI and scene events, replies to requests the
backend never makes (renders, local storage), share-URL requests, text frames,
frames above :data:`MAX_MESSAGE_BYTES` and bytes that do not decode. What is
passed is the decoded message as viser's own serializer encodes it, never the
browser's bytes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
from viser import _messages

MAX_MESSAGE_BYTES = 4096          # a camera message is ~250 bytes, a control's update ~80
MAX_IMAGE_PIXELS = 16384          # per side: larger than any screen
_CAMERA_FIELDS = {"wxyz": 4, "position": 3, "look_at": 3, "up_direction": 3}


class Refused(Exception):
    """A browser message the relay does not pass on; ``reason`` says which kind."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class Control:
    """A display control a client may set: a slider's range or a dropdown's options."""

    minimum: float | None = None
    maximum: float | None = None
    options: tuple[str, ...] | None = None

    def value(self, raw):
        """``raw`` as the control's value (a float for a slider, the option for a
        dropdown); :class:`Refused` when the control cannot take it."""
        if self.options is not None:
            if isinstance(raw, str) and raw in self.options:
                return raw
            raise Refused("option")
        if isinstance(raw, bool) or not isinstance(raw, int | float) or not math.isfinite(raw):
            raise Refused("value")
        if not self.minimum <= raw <= self.maximum:
            raise Refused("range")
        return float(raw)


def screen(data: bytes | None, control_of: Callable[[str], Control | None]) -> bytes:
    """The bytes to send viser for one browser frame; :class:`Refused` when none.

    Parameters
    ----------
    data : bytes or None
        The frame's bytes; None for a text frame.
    control_of : callable
        The sending client's own display control with this uuid, or None.
    """
    if not isinstance(data, bytes):
        raise Refused("text")
    if len(data) > MAX_MESSAGE_BYTES:
        raise Refused("size")
    try:
        message = msgspec.msgpack.decode(data)
    except (msgspec.DecodeError, RecursionError):
        raise Refused("undecodable") from None
    if not isinstance(message, dict):
        raise Refused("undecodable")
    kind = message.pop("type", None)
    if kind == "ViewerCameraMessage":
        passed = _camera(message)
    elif kind == "GuiUpdateMessage":
        passed = _control_update(message, control_of)
    else:
        raise Refused("type")
    return msgspec.msgpack.encode(passed.as_serializable_dict())


def _camera(fields: dict) -> _messages.ViewerCameraMessage:
    if set(fields) != set(_CAMERA_FIELDS) | {"fov", "near", "far", "image_height", "image_width"}:
        raise Refused("fields")
    vectors = {name: _numbers(fields[name], length) for name, length in _CAMERA_FIELDS.items()}
    fov, near, far = (_numbers([fields[name]], 1)[0] for name in ("fov", "near", "far"))
    height, width = fields["image_height"], fields["image_width"]
    if not (0.0 < fov < math.pi and 0.0 < near < far):
        raise Refused("camera")
    for side in (height, width):
        if isinstance(side, bool) or not isinstance(side, int) or not 0 < side <= MAX_IMAGE_PIXELS:
            raise Refused("camera")
    return _messages.ViewerCameraMessage(fov=fov, near=near, far=far, image_height=height, image_width=width,
                                         **vectors)


def _numbers(raw, length: int) -> tuple[float, ...]:
    if not isinstance(raw, list | tuple) or len(raw) != length:
        raise Refused("camera")
    if not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in raw):
        raise Refused("camera")
    return tuple(float(x) for x in raw)


def _control_update(fields: dict, control_of: Callable[[str], Control | None]) -> _messages.GuiUpdateMessage:
    uuid, updates = fields.get("uuid"), fields.get("updates")
    if set(fields) != {"uuid", "updates"} or not isinstance(uuid, str):
        raise Refused("fields")
    control = control_of(uuid)
    if control is None:
        raise Refused("not its control")
    if not isinstance(updates, dict) or set(updates) != {"value"}:
        raise Refused("attribute")
    return _messages.GuiUpdateMessage(uuid, {"value": control.value(updates["value"])})
