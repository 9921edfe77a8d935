"""Transport limits: bounded telemetry requests, a hub reader no client can slow,
capped request bodies and websocket messages, and a bridge that reports a broken
worker link as "worker unavailable".

These run without a worker: the hub reads a fake snapshot source, the body limit
wraps a tiny ASGI app, the bridge talks to a socket that is closed under it.
"""

from __future__ import annotations

import asyncio
import math
import time

import pytest

from backend.runtime import telemetry


# ---- telemetry requests -----------------------------------------------------------------------------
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
        while fake.reads < 20:                          # 0.2 s at 100 Hz; none paced at 0.1 Hz
            await asyncio.sleep(0.01)
        late = hub.subscribe(["time"], rate_hz=50.0)     # arrives while the reader runs
        while late.queue.qsize() < 1:
            await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task                                   # shutdown does not hang either

    # A reader paced by the 0.1 Hz client would read once in 10 s: the 20 s bound ends that
    # (the 100 Hz reader takes ~0.25 s; the bound only has to exceed what a loaded machine needs).
    asyncio.run(asyncio.wait_for(scenario(), 20.0))


def test_all_subscribers_together_get_at_most_the_message_budget():
    """However many viewers ask, the hub sends at most MAX_MESSAGES_PER_S a second in
    all (each one's rate scaled down alike), so the event loop keeps time for e-stops."""
    async def scenario() -> list[int]:
        hub = telemetry.TelemetryHub("unused", read_rate_hz=100.0)
        fake = _FakeReader()
        hub.reader = lambda: fake
        subscribers = [hub.subscribe(["time"], rate_hz=100.0) for _ in range(40)]   # 4000 a second asked
        counts = [0] * len(subscribers)

        async def drain(k: int) -> None:
            while True:
                await subscribers[k].queue.get()
                counts[k] += 1

        drains = [asyncio.create_task(drain(k)) for k in range(len(subscribers))]
        started = time.monotonic()
        task = asyncio.create_task(hub.run())
        await asyncio.sleep(1.0)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        ran_s = time.monotonic() - started             # ≥ 1 s: longer on a loaded machine
        for t in drains:
            t.cancel()
        await asyncio.gather(*drains, return_exceptions=True)
        return counts, ran_s

    counts, ran_s = asyncio.run(asyncio.wait_for(scenario(), 30.0))
    budget = telemetry.MAX_MESSAGES_PER_S
    # over the time the hub ran (not the nominal second), with 0.2 s of slack for the catch-up
    assert sum(counts) <= budget * (ran_s + 0.2), (sum(counts), budget, ran_s)
    assert sum(counts) > 0 and min(counts) >= 0.5 * sum(counts) / len(counts), counts   # alike, none starved


def test_a_dropped_subscriber_gets_the_dropped_marker_at_once():
    hub = telemetry.TelemetryHub("unused", read_rate_hz=100.0)
    subscription = hub.subscribe(["time"], rate_hz=50.0)
    for _ in range(telemetry.QUEUE_SIZE + telemetry.DROP_AFTER):
        hub._offer(subscription, "{}")
    assert subscription.dropped and subscription not in hub.subscribers
    assert subscription.queue.qsize() == 1 and subscription.queue.get_nowait() is telemetry.DROPPED


def test_the_hub_refuses_an_unbounded_read_rate():
    with pytest.raises(ValueError):
        telemetry.TelemetryHub("unused", read_rate_hz=1e-7)


# ---- request bodies and websocket messages -----------------------------------------------------------
def _capped_app():
    from starlette.applications import Starlette
    from starlette.responses import JSONResponse
    from starlette.routing import Route, WebSocketRoute
    from starlette.websockets import WebSocketDisconnect

    from backend.api.body_limit import BodyLimit

    async def echo(request):
        return JSONResponse({"received": len(await request.body())})

    async def ws_echo(websocket):
        await websocket.accept()
        try:
            while True:
                await websocket.send_text(str(len(await websocket.receive_text())))
        except WebSocketDisconnect:
            pass

    return BodyLimit(Starlette(routes=[Route("/echo", echo, methods=["POST"]), WebSocketRoute("/ws", ws_echo)]))


def test_a_body_above_64_kib_is_refused_with_413_chunked_or_not():
    from fastapi.testclient import TestClient

    from backend.api.body_limit import MAX_BODY_BYTES

    with TestClient(_capped_app()) as client:
        assert client.post("/echo", content=b"x" * MAX_BODY_BYTES).json() == {"received": MAX_BODY_BYTES}
        declared = client.post("/echo", content=b"x" * (1 << 20))                     # Content-Length
        assert declared.status_code == 413 and "larger than" in declared.json()["detail"]
    # chunked: no Content-Length, 16 pieces of 8 KiB; refused as the cap is passed
    chunks = [{"type": "http.request", "body": b"x" * 8192, "more_body": i < 15} for i in range(16)]
    sent: list[dict] = []

    async def receive():
        return chunks.pop(0) if chunks else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": "/echo", "raw_path": b"/echo", "query_string": b"", "root_path": "",
             "headers": [(b"transfer-encoding", b"chunked")], "client": ("127.0.0.1", 1),
             "server": ("127.0.0.1", 80)}
    asyncio.run(_capped_app()(scope, receive, send))
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 413
    assert len(chunks) == 7                        # reading stopped at the ninth chunk (72 KiB)
    assert [m for m in sent if m["type"] == "http.response.start"] == [sent[0]]   # one answer only


def test_a_websocket_message_above_64_kib_closes_with_1009():
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from backend.api.body_limit import MAX_BODY_BYTES

    with TestClient(_capped_app()) as client, client.websocket_connect("/ws") as ws:
        ws.send_text("x" * 1000)
        assert ws.receive_text() == "1000"
        ws.send_text("x" * (MAX_BODY_BYTES + 1))
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_text()
        assert closed.value.code == 1009


# ---- tokens out of the logs --------------------------------------------------------------------------
def _filtered(logger_name: str, message: str, args) -> str:
    import logging

    from backend.api import token_redaction

    token_redaction.install()
    token_redaction.install()                                   # idempotent
    logger = logging.getLogger(logger_name)
    assert sum(isinstance(f, token_redaction.RedactSecrets) for f in logger.filters) == 1
    record = logging.LogRecord(logger_name, logging.INFO, __file__, 1, message, args, None)
    assert logger.filter(record)
    return record.getMessage()


def test_query_tokens_are_redacted_from_uvicorn_records():
    message = _filtered("uvicorn.access", '%s - "%s %s HTTP/%s" %d',
                        ("127.0.0.1:5", "GET", "/ws/telemetry?a=1&token=s3cr3t&b=2", "1.1", 200))
    assert "s3cr3t" not in message and "token=[redacted]&b=2" in message and "a=1" in message


def test_invitation_paths_are_redacted_from_uvicorn_records():
    token = "Zk3_invitation-Token-0123456789"
    access = _filtered("uvicorn.access", '%s - "%s %s HTTP/%s" %d',
                       ("10.0.0.7:5", "GET", f"/lbcb/invite/{token}", "1.1", 200))
    assert token not in access and '"GET /lbcb/invite/[redacted] HTTP/1.1" 200' in access
    posted = _filtered("uvicorn.access", '%s - "%s %s HTTP/%s" %d',
                       ("10.0.0.7:5", "POST", f"/invite/{token}?x=1", "1.1", 303))
    assert token not in posted and "/invite/[redacted]?x=1" in posted


def test_credentials_in_headers_and_trace_scopes_are_redacted():
    """What ``--log-level trace`` logs (the ASGI scope) and any header line that reaches a log."""
    scope = {"type": "http", "path": "/invite/tok3n-in-the-path-0000", "raw_path": b"/invite/tok3n-in-the-path-0000",
             "query_string": b"token=tok3n-in-the-query", "headers": "<...>"}
    trace = _filtered("uvicorn.asgi", "%s [%d] Started scope=%s", ("127.0.0.1:5 - ASGI", 1, scope))
    assert "tok3n" not in trace and "b'token=[redacted]'" in trace and "'/invite/[redacted]'" in trace
    headers = _filtered("uvicorn.error", "headers %s",
                        ([(b"authorization", b"Bearer s3ss10n"), (b"cookie", b"a=1; lbcb_session=c00k1e")],))
    assert "s3ss10n" not in headers and "c00k1e" not in headers and "a=1" in headers
    line = _filtered("uvicorn.error", "Authorization: Bearer s3ss10n, Referer: https://h/invite/t0k3n", ())
    assert line == "Authorization: Bearer [redacted], Referer: https://h/invite/[redacted]"


def test_histories_are_bounded_in_concurrency_and_count():
    import threading
    from concurrent.futures import ThreadPoolExecutor

    release, lock = threading.Event(), threading.Lock()
    running, most, calls = [0], [0], [0]

    def slow_history(shm_name, signals, seconds, period_s):
        with lock:
            calls[0] += 1
            running[0] += 1
            most[0] = max(most[0], running[0])
        release.wait(5.0)
        with lock:
            running[0] -= 1
        return '{"type": "history"}'

    async def scenario():
        hub = telemetry.TelemetryHub("unused")
        hub.history_executor = ThreadPoolExecutor(8)      # the job is a closure here, not picklable
        hub.history_job = slow_history
        # distinct lengths: requests that differ are not shared
        waiting = [asyncio.create_task(hub.history_text(("time",), 0.5 * n))
                   for n in range(telemetry.HISTORY_CONCURRENCY + telemetry.HISTORY_WAITING)]
        await asyncio.sleep(0.2)
        with pytest.raises(telemetry.HistoryBusy):
            await hub.history_text(("time",), 59.0)           # one too many: refused at once
        shared = asyncio.create_task(hub.history_text(("time",), 0.0))   # identical to the first: shared
        release.set()
        return await asyncio.gather(*waiting, shared)

    texts = asyncio.run(asyncio.wait_for(scenario(), 10.0))
    assert all('"type": "history"' in text for text in texts)
    assert most[0] <= telemetry.HISTORY_CONCURRENCY, most[0]
    assert calls[0] == telemetry.HISTORY_CONCURRENCY + telemetry.HISTORY_WAITING   # the shared one cost nothing


# ---- the session cache of the e-stop path ------------------------------------------------------------
def test_the_session_cache_answers_from_memory_and_refreshes_in_the_background(monkeypatch):
    from datetime import timedelta

    from backend.api import session_cache

    lookups: list[str] = []
    clock = [1000.0]
    cache = session_cache.SessionCache(sessionmaker=None, idle_timeout=timedelta(minutes=30), ttl_s=10.0,
                                       clock=lambda: clock[0])

    def lookup(token):
        lookups.append(token)
        user = session_cache.SessionUser(1, "operator1", "operator") if token == "good" else None
        cache._remember(session_cache.hash_token(token), user)
        return user

    monkeypatch.setattr(cache, "lookup", lookup)

    async def scenario():
        first = await cache.resolve("good")
        again = await cache.resolve("good")                 # fresh: from memory
        clock[0] += 6.0                                     # older than half the TTL
        stale_but_valid = await cache.resolve("good")       # answered at once, refreshed behind
        await asyncio.sleep(0.1)
        clock[0] += 10.5                                    # past the TTL, even since the refresh
        expired = await cache.resolve("good")
        nobody = await cache.resolve("bad")
        return first, again, stale_but_valid, expired, nobody

    first, again, stale, expired, nobody = asyncio.run(scenario())
    assert first == again == stale == expired and first.role == "operator"
    assert nobody is None
    assert lookups == ["good", "good", "good", "bad"]       # first, background refresh, after expiry, bad
    cache.close()


def test_an_urgent_lookup_does_not_queue_behind_handshakes_with_unknown_tokens(monkeypatch):
    import threading
    from datetime import timedelta

    from backend.api import session_cache

    cache = session_cache.SessionCache(sessionmaker=None, idle_timeout=timedelta(minutes=30))
    stuck = threading.Event()

    def lookup(token):
        if token.startswith("bogus"):
            stuck.wait(5.0)                                  # a database that does not answer them
            return None
        return session_cache.SessionUser(1, "operator1", "operator")

    monkeypatch.setattr(cache, "lookup", lookup)

    async def scenario():
        handshakes = [asyncio.ensure_future(cache.resolve(f"bogus-{n}"))
                      for n in range(4 * session_cache.LOOKUP_THREADS)]
        await asyncio.sleep(0.05)
        try:
            return await asyncio.wait_for(cache.resolve("operator-token", urgent=True), 2.0)
        finally:
            stuck.set()
            await asyncio.gather(*handshakes)

    assert asyncio.run(scenario()).role == "operator"
    cache.close()


# ---- the connection cap's exemption ------------------------------------------------------------------
def test_only_the_trusted_proxies_are_exempt_from_the_connection_cap():
    """Behind a proxy every viewer arrives from its address: the proxy, and nobody else, is exempt."""
    from types import SimpleNamespace

    from backend.api.connection_limits import _exempt

    proxied = SimpleNamespace(proxy_headers=True, forwarded_allow_ips=["127.0.0.1", "10.1.0.0/16", "*"])
    assert _exempt(proxied, "127.0.0.1") and _exempt(proxied, "10.1.2.3")
    assert not _exempt(proxied, "10.2.0.1") and not _exempt(proxied, "::1")
    assert not _exempt(SimpleNamespace(proxy_headers=True, forwarded_allow_ips="192.0.2.1,192.0.2.2"), "192.0.2.3")
    assert _exempt(SimpleNamespace(proxy_headers=True, forwarded_allow_ips="192.0.2.1,192.0.2.2"), "192.0.2.2")
    assert not _exempt(SimpleNamespace(proxy_headers=False, forwarded_allow_ips="127.0.0.1,::1"), "127.0.0.1")
