"""The hub's message budget is shared fairly per login session, operators first.

One viewer opening many sockets, or many viewers at the top rate, must not lower an
operator's telemetry, nor another viewer session's; nor must an event loop that falls
behind. The shares are checked as figures (:func:`telemetry.fair_shares`) and as
messages: the hub's :meth:`publish` driven read by read on a virtual clock, so nothing
depends on how loaded the machine is.
"""

from __future__ import annotations

import asyncio

import pytest

from backend.runtime import telemetry

READ_HZ = 100.0
SECONDS = 10.0                   # of virtual time per run


def _viewer_sockets(hub, sessions: int, sockets: int = 300, rate_hz: float = 100.0) -> list:
    """``sockets`` viewer subscriptions at ``rate_hz``, spread over ``sessions`` sessions."""
    return [hub.subscribe(["time"], rate_hz=rate_hz, session=f"viewer-{k % sessions}", role="viewer")
            for k in range(sockets)]


class _Reads:
    """The hub's reads at ``READ_HZ`` on a virtual clock, each subscriber's queue emptied
    after every read (clients that keep up)."""

    def __init__(self, hub):
        self.hub, self.reads = hub, 0

    def run(self, seconds: float = SECONDS, lateness_s: float | None = None) -> dict:
        """Messages each subscriber took over the next ``seconds``; with ``lateness_s``, each
        read is noted as that late (as :meth:`TelemetryHub.run` notes it) before it publishes."""
        counts = dict.fromkeys(self.hub.subscribers, 0)
        for _ in range(round(seconds * READ_HZ)):
            now = self.reads / READ_HZ
            self.reads += 1
            if lateness_s is not None:
                self.hub.pace(lateness_s, now)
            self.hub.publish({"time": now}, now)
            for subscription in counts:
                while not subscription.queue.empty():
                    subscription.queue.get_nowait()
                    counts[subscription] += 1
        return counts


# ---- the shares ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("sessions", [1, 300], ids=["one-session", "300-sessions"])
def test_an_operator_gets_its_rate_beside_300_viewer_sockets_at_100_hz(sessions):
    hub = telemetry.TelemetryHub("unused")
    viewers = _viewer_sockets(hub, sessions)
    operator = hub.subscribe(["time"], rate_hz=20.0, session="operator", role="operator")
    shares = telemetry.fair_shares(hub.subscribers)
    assert shares[operator] == pytest.approx(20.0)
    assert next(iter(shares)) is operator                      # offered first at every read
    assert sum(shares.values()) <= telemetry.MAX_MESSAGES_PER_S * (1 + 1e-9)
    assert min(shares[v] for v in viewers) > 0


def test_a_session_with_many_sockets_gets_no_more_than_a_session_with_one():
    hub = telemetry.TelemetryHub("unused")
    crowd = [hub.subscribe(["time"], rate_hz=100.0, session="many", role="viewer") for _ in range(300)]
    others = [hub.subscribe(["time"], rate_hz=100.0, session=f"one-{k}", role="viewer") for k in range(20)]
    shares = telemetry.fair_shares(hub.subscribers)
    each_other = shares[others[0]]
    assert all(shares[o] == pytest.approx(each_other) for o in others)
    assert sum(shares[c] for c in crowd) <= each_other * (1 + 1e-9)
    # the budget is shared out, not left unused: 21 sessions share it equally
    assert sum(shares.values()) == pytest.approx(telemetry.MAX_MESSAGES_PER_S)


def test_a_session_asks_at_most_its_bound_however_many_sockets_it_opens():
    hub = telemetry.TelemetryHub("unused")
    alone = [hub.subscribe(["time"], rate_hz=100.0, session="alone", role="viewer") for _ in range(8)]
    shares = telemetry.fair_shares(hub.subscribers)
    assert sum(shares[s] for s in alone) == pytest.approx(telemetry.SESSION_MAX_RATE_HZ)
    assert all(shares[s] == pytest.approx(telemetry.SESSION_MAX_RATE_HZ / 8) for s in alone)


def test_a_session_below_its_bound_gets_what_each_socket_asks():
    hub = telemetry.TelemetryHub("unused")
    shell = hub.subscribe(["time"], rate_hz=20.0, session="tab", role="viewer")
    page = hub.subscribe(["time"], rate_hz=50.0, session="tab", role="viewer")
    shares = telemetry.fair_shares(hub.subscribers)
    assert (shares[shell], shares[page]) == (pytest.approx(20.0), pytest.approx(50.0))


def test_operators_cannot_take_the_whole_budget_either():
    hub = telemetry.TelemetryHub("unused")
    operators = [hub.subscribe(["time"], rate_hz=100.0, session=f"operator-{k}", role=role)
                 for k, role in enumerate(["operator", "admin"] * 10)]
    viewer = hub.subscribe(["time"], rate_hz=20.0, session="viewer", role="viewer")
    shares = telemetry.fair_shares(hub.subscribers)
    assert sum(shares[o] for o in operators) == pytest.approx(telemetry.OPERATOR_SHARE * telemetry.MAX_MESSAGES_PER_S)
    assert shares[viewer] == pytest.approx(20.0)


# ---- the messages, read by read --------------------------------------------------------------------------
@pytest.mark.parametrize("sessions", [1, 38, 300], ids=["one-session", "38-sessions", "300-sessions"])
def test_the_operator_receives_20_messages_a_second_beside_300_viewer_sockets(sessions):
    hub = telemetry.TelemetryHub("unused", read_rate_hz=READ_HZ)
    _viewer_sockets(hub, sessions)
    operator = hub.subscribe(["time"], rate_hz=20.0, session="operator", role="operator")
    counts = _Reads(hub).run()
    assert 19.5 <= counts[operator] / SECONDS <= 20.5, counts[operator]
    # and the hub keeps to its budget (each subscriber's first message comes at once)
    assert sum(counts.values()) <= telemetry.MAX_MESSAGES_PER_S * SECONDS + len(counts), sum(counts.values())


def test_a_viewer_session_with_many_sockets_receives_no_more_than_one_with_a_single_socket():
    hub = telemetry.TelemetryHub("unused", read_rate_hz=READ_HZ)
    crowd = [hub.subscribe(["time"], rate_hz=100.0, session="many", role="viewer") for _ in range(8)]
    single = [hub.subscribe(["time"], rate_hz=100.0, session=f"one-{k}", role="viewer") for k in range(20)]
    counts = _Reads(hub).run()
    least_single = min(counts[s] for s in single)
    # the 8 sockets together; each may be a message ahead at the end of the window
    assert sum(counts[c] for c in crowd) <= least_single + len(crowd), \
        (sum(counts[c] for c in crowd), least_single)
    assert least_single / SECONDS >= 0.95 * telemetry.MAX_MESSAGES_PER_S / 21


def test_a_share_that_grows_takes_effect_at_the_next_read():
    """A subscriber squeezed to a slow share by a crowd gets its own rate back as soon as
    the crowd leaves, not after the long period it had."""
    hub = telemetry.TelemetryHub("unused", read_rate_hz=READ_HZ)
    crowd = _viewer_sockets(hub, sessions=300, sockets=3000)       # 301 sessions: ~3.3 Hz each
    mine = hub.subscribe(["time"], rate_hz=20.0, session="mine", role="viewer")
    reads = _Reads(hub)
    reads.run(seconds=1.0)
    for subscription in crowd:
        hub.unsubscribe(subscription)
    counts = reads.run(seconds=1.0)
    assert counts[mine] >= 19, counts[mine]


# ---- a loop that falls behind ----------------------------------------------------------------------------
def test_a_loop_that_falls_behind_slows_the_viewers_not_the_operator():
    hub = telemetry.TelemetryHub("unused", read_rate_hz=READ_HZ)
    viewers = _viewer_sockets(hub, sessions=38)
    operator = hub.subscribe(["time"], rate_hz=20.0, session="operator", role="operator")
    reads = _Reads(hub)
    behind = reads.run(seconds=5.0, lateness_s=0.03)               # every read woke 30 ms late
    assert hub.viewer_part == telemetry.MIN_VIEWER_PART
    assert behind[operator] >= 19.5 * 5.0, behind[operator]
    shares = telemetry.fair_shares(hub.subscribers, viewer_part=hub.viewer_part)
    assert sum(shares[v] for v in viewers) == pytest.approx(
        telemetry.MIN_VIEWER_PART * (telemetry.MAX_MESSAGES_PER_S - 20.0))
    # on time again: the viewers get their part back, step by step
    reads.run(seconds=10.0, lateness_s=0.001)
    assert hub.viewer_part == 1.0
    counts = reads.run(seconds=5.0, lateness_s=0.001)
    assert sum(counts[v] for v in viewers) >= 0.95 * 5.0 * (telemetry.MAX_MESSAGES_PER_S - 20.0)
    assert counts[operator] >= 19.5 * 5.0


def test_the_reader_notes_how_late_the_loop_wakes_it():
    """``run`` paces itself on its clock: reads that wake late cut the viewers' part."""
    class _Snapshot:
        reads = 0

        def snapshot(self):
            self.reads += 1
            return {"time": float(self.reads)}

    calls = [0]

    def late_clock() -> float:                  # 60 ms pass between any two looks: 50 ms late
        calls[0] += 1
        return 0.06 * calls[0]

    async def scenario() -> float:
        hub = telemetry.TelemetryHub("unused", read_rate_hz=READ_HZ, clock=late_clock)
        source = _Snapshot()
        hub.reader = lambda: source
        hub.subscribe(["time"], rate_hz=20.0, session="viewer", role="viewer")
        task = asyncio.create_task(hub.run())
        while source.reads < 60:                # ~12 pacing windows of the late clock
            await asyncio.sleep(0.01)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        return hub.viewer_part

    assert asyncio.run(asyncio.wait_for(scenario(), 30.0)) == telemetry.MIN_VIEWER_PART
