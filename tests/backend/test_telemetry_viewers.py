"""The watcher count in telemetry samples counts people (login sessions), not sockets: the
monitoring page's own subscription beside the shell's does not count its viewer twice."""

from __future__ import annotations

import asyncio
import json

from backend.runtime import telemetry


class _FakeReader:
    def snapshot(self):
        return {"time": 1.0, "period_s": 1e-3}


def _watchers_seen(sessions: list) -> int:
    async def scenario() -> int:
        hub = telemetry.TelemetryHub("unused", read_rate_hz=100.0)
        hub.reader = lambda: _FakeReader()
        subscriptions = [hub.subscribe(["time"], rate_hz=20.0, session=s) for s in sessions]
        task = asyncio.create_task(hub.run())
        message = json.loads(await asyncio.wait_for(subscriptions[0].queue.get(), 2.0))
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return message["watchers"]

    return asyncio.run(asyncio.wait_for(scenario(), 5.0))


def test_two_sockets_of_one_session_are_one_watcher():
    assert _watchers_seen(["session-a", "session-a", "session-b"]) == 2


def test_subscriptions_without_a_session_count_one_each():
    assert _watchers_seen([None, None, "session-a"]) == 3
