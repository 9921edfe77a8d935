"""One remote controller at a time, and a clean handover: a session opened while the
previous one is being closed (a coordinator that reconnects right after DIE or
close-session, before the gateway's thread for the old connection has run) waits
for the slot instead of being refused; a session that really holds control still
refuses the newcomer, after the grace.

Found in CI under load: the hybrid remote-site tests open a new binary session
right after closing one and were refused ("ended the session").
"""

from __future__ import annotations

import threading
import time

import pytest

from backend.gateway.access import HANDOVER_GRACE_S, SingleController
from backend.gateway.remote_box import RemoteRefused


class _Box:
    def __init__(self):
        self.opened: list[tuple[str, str]] = []
        self.closed = 0

    def open(self, client, session):
        self.opened.append((client, session))

    def close(self):
        self.closed += 1


def test_a_session_opened_during_the_previous_ones_close_gets_the_slot():
    box = _Box()
    controller = SingleController(box)
    controller.open("127.0.0.1", "first")
    closer = threading.Timer(0.2, controller.close)     # the old connection's thread, late
    closer.start()
    controller.open("127.0.0.1", "second")
    closer.join()
    assert box.opened == [("127.0.0.1", "first"), ("127.0.0.1", "second")]
    assert box.closed == 1 and controller.holder == ("127.0.0.1", "second")


def test_a_session_that_holds_control_still_refuses_a_second_one():
    box = _Box()
    controller = SingleController(box)
    controller.open("127.0.0.1", "first")
    start = time.monotonic()
    with pytest.raises(RemoteRefused, match="first from 127.0.0.1.*holds control"):
        controller.open("127.0.0.2", "second")
    assert time.monotonic() - start >= HANDOVER_GRACE_S * 0.99       # waited the grace, no longer needed
    assert box.opened == [("127.0.0.1", "first")] and controller.holder == ("127.0.0.1", "first")
