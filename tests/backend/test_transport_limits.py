"""Transport limits: bounded telemetry requests, a hub reader no client can slow,
capped request bodies and websocket messages, and a bridge that reports a broken
worker link as "worker unavailable".

These run without a worker: the hub reads a fake snapshot source, the body limit
wraps a tiny ASGI app, the bridge talks to a socket that is closed under it.
"""

from __future__ import annotations

import asyncio
import math

import pytest

from backend.runtime import telemetry


# ---- telemetry requests (item 8) ----------------------------------------------------------------------
@pytest.mark.parametrize("request_message, mentions", [
    ({"signals": ["time"], "rate_hz": 1e-7}, "rate_hz"),          # the reader would sleep 10^7 s
    ({"signals": ["time"], "rate_hz": 0.0}, "rate_hz"),
    ({"signals": ["time"], "rate_hz": 101}, "rate_hz"),
    ({"signals": ["time"], "rate_hz": math.inf}, "rate_hz"),
    ({"signals": ["time"], "rate_hz": True}, "rate_hz"),
    ({"signals": ["time"], "rate_hz": 10, "history_s": 61}, "history_s"),
    ({"signals": ["time"], "rate_hz": 10, "history_s": math.nan}, "history_s"),
    ({"signals": ["time"], "rate_hz": 10, "history_s": 1e300}, "history_s"),
    ({"signals": "time", "rate_hz": 10}, "list"),
    ({"signals": ["time", 3], "rate_hz": 10}, "list"),
    ({"signals": ["time"] * 10_000, "rate_hz": 10}, "at most"),
    (["time"], "object"),
])
def test_every_subscription_parameter_is_bounded(request_message, mentions):
    with pytest.raises(ValueError, match=mentions):
        telemetry.parse_subscription(request_message)


def test_a_bounded_subscription_is_accepted_with_its_defaults():
    parsed = telemetry.parse_subscription({"signals": ["time", "stroke", "time"], "rate_hz": 0.1})
    assert parsed.signals == ("time", "stroke") and parsed.rate_hz == 0.1 and parsed.history_s == 10.0
    assert telemetry.parse_subscription({"history_s": 0}).signals == telemetry.DEFAULT_SIGNALS


class _FakeReader:
    """A snapshot source that counts its reads."""

    def __init__(self):
        self.reads = 0

    def snapshot(self):
        self.reads += 1
        return {"time": float(self.reads), "period_s": 1e-3}


def test_the_hub_reads_at_its_own_rate_whatever_a_client_asks():
    async def scenario() -> tuple[int, int]:
        hub = telemetry.TelemetryHub("unused", read_rate_hz=100.0)
        fake = _FakeReader()
        hub.reader = lambda: fake
        hub.subscribe(["time"], rate_hz=0.1)           # the slowest a client may ask for
        task = asyncio.create_task(hub.run())
        await asyncio.sleep(0.3)
        late = hub.subscribe(["time"], rate_hz=50.0)     # arrives while the reader runs
        await asyncio.sleep(0.5)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task                                   # shutdown does not hang either
        return fake.reads, late.queue.qsize()

    reads, delivered = asyncio.run(asyncio.wait_for(scenario(), 5.0))
    # 100 Hz for 0.8 s is 80 reads; a reader paced by the 0.1 Hz client would make none
    assert reads >= 20, reads
    assert delivered >= 1, "the 50 Hz client got nothing while a 0.1 Hz client was subscribed"


def test_the_hub_refuses_an_unbounded_read_rate():
    with pytest.raises(ValueError):
        telemetry.TelemetryHub("unused", read_rate_hz=1e-7)
