"""``telemetry_fairness`` for ``lbcb-om bench``: an operator's telemetry among 300 viewer sockets.

A real ``lbcb-om serve`` (:func:`backend.benchmarks._served`: backend, worker,
plant). ``viewers`` viewer sockets subscribe at 100 Hz from as many viewer
sessions as the per-session socket cap needs (each session its own viewer user,
made through the API, and its own loopback address, as viewers on their own
machines would be), opened and read in a process of their own; then an
operator's socket subscribes at 20 Hz, read in this process. Over ``seconds``
the operator's received messages per second are counted (the target: at least
``OPERATOR_TARGET_HZ`` of its 20), beside its latency and what the viewers got.

The figure is evidence only if the load happened (:func:`check_viewers`): every
viewer socket must have opened (its history received) and received samples
during the window, and still be open at its end (their process still running),
and the viewers together must have received at least
``VIEWER_MESSAGES_FLOOR_PER_S``; otherwise :class:`BenchmarkConditionNotMet` is
raised with the reason and the counts (``lbcb-om bench`` then exits 1). The counts, the machine's load average and
its CPU count are printed (stderr) and returned.
"""

from __future__ import annotations

import asyncio
import json
import math
import multiprocessing
import os
import sys
import time

import httpx
import numpy as np

from backend.api.socket_quota import MAX_SOCKETS_PER_SESSION
from backend.benchmarks import _ready_client, _served
from backend.runtime.telemetry import MAX_MESSAGES_PER_S, MIN_VIEWER_PART
from control_worker.benchmark_conditions import BenchmarkConditionNotMet, require

VIEWER_RATE_HZ = 100.0
OPERATOR_RATE_HZ = 20.0
OPERATOR_TARGET_HZ = 19.0
SIGNALS = ["time", "wall_time"]
OPEN_TIMEOUT_S = 90.0          # for all viewer sockets to open
WARM_UP_S = 2.0                # after the operator subscribes, before the window
PASSWORD = "bench-fairness-password"
# The viewer sockets' states, in the shared array the viewer process writes.
CONNECTING, OPEN, CLOSED = 0, 1, 2
# The viewers together must receive at least this many messages a second over the window. The
# hub gives them at least MIN_VIEWER_PART of the budget (a tenth of MAX_MESSAGES_PER_S, ~100/s)
# even while its reader wakes late; half that leaves room for a loaded viewer process reading
# late. Less, and every socket may have received something and still the viewers' load (the
# budget the operator's 20 Hz is fair against) was not on the server.
VIEWER_MESSAGES_FLOOR_PER_S = 0.5 * MIN_VIEWER_PART * MAX_MESSAGES_PER_S


def telemetry_fairness(seconds: float = 10.0, viewers: int = 300) -> dict:
    """The operator's received messages/s at 20 Hz beside ``viewers`` sockets at 100 Hz.

    Returns
    -------
    dict
        ``operator_messages_per_s`` (arrivals over the window), ``operator_worker_rate_hz``
        (the same on the worker's clock), its latency p50/p95 (ms), whether the target was
        met, the viewer sockets open and receiving, their messages/s (total, min, median,
        max per socket), the sessions they came from, the load average and the CPU count.
    """
    sessions = math.ceil(viewers / MAX_SOCKETS_PER_SESSION)
    with _served() as (base, _server, _data_dir):
        admin = _ready_client(base)
        viewer_tokens = [_user_token(admin, f"fair-viewer-{k}", "viewer") for k in range(sessions)]
        operator_token = _user_token(admin, "fair-operator", "operator")
        url = base.replace("http://", "ws://") + "/ws/telemetry"
        context = multiprocessing.get_context("spawn")
        states, counts = context.Array("b", viewers), context.Array("q", viewers)
        failures, stop = context.Queue(), context.Event()
        crowd = context.Process(target=_viewers, args=(url, viewer_tokens, viewers, states, counts, failures, stop),
                                daemon=True)
        crowd.start()
        try:
            _wait_open(states, failures, crowd, viewers)
            figures = _measure_operator(url, operator_token, seconds, states, counts, failures, viewers, crowd)
        finally:
            stop.set()
            crowd.join(20)
            if crowd.is_alive():
                crowd.kill()
    figures.update(viewer_sessions=sessions, sockets_per_session=MAX_SOCKETS_PER_SESSION)
    _report(figures)
    return figures


def _user_token(admin: httpx.Client, username: str, role: str) -> str:
    admin.post("/api/users", json={"username": username, "password": PASSWORD, "role": role}).raise_for_status()
    response = httpx.post(f"{admin.base_url}/api/auth/login", json={"username": username, "password": PASSWORD},
                          timeout=15)
    response.raise_for_status()
    return response.json()["token"]


def _failures(failures, most: int = 5) -> list[str]:
    found = []
    while not failures.empty() and len(found) < most:
        found.append(failures.get_nowait())
    return found


def _wait_open(states, failures, crowd, viewers: int) -> None:
    deadline = time.monotonic() + OPEN_TIMEOUT_S
    while True:
        opened = sum(1 for s in states if s == OPEN)
        closed = sum(1 for s in states if s == CLOSED)
        if opened == viewers:
            return
        if closed or not crowd.is_alive() or time.monotonic() > deadline:
            raise BenchmarkConditionNotMet(
                f"{opened} of {viewers} viewer sockets opened, {closed} failed or closed"
                + ("" if crowd.is_alive() else ", the viewer process ended") + f": {_failures(failures)}",
                {"viewer_sockets_open": opened, "viewer_sockets_failed": closed})
        time.sleep(0.2)


def _measure_operator(url: str, token: str, seconds: float, states, counts, failures, viewers: int,
                      crowd=None) -> dict:
    from websockets.sync.client import connect

    arrivals: list[float] = []
    worker_times: list[float] = []
    latencies: list[float] = []
    with connect(url, open_timeout=30, ping_interval=None, compression=None,
                 additional_headers={"Authorization": f"Bearer {token}"}) as ws:
        ws.send(json.dumps({"signals": SIGNALS, "rate_hz": OPERATOR_RATE_HZ, "history_s": 0}))
        first = json.loads(ws.recv(timeout=30))
        if first.get("type") != "history":
            raise BenchmarkConditionNotMet(f"the operator's socket was answered {first!r:.200}")
        warm_until = time.monotonic() + WARM_UP_S
        while time.monotonic() < warm_until:
            ws.recv(timeout=10)
        before = list(counts)
        started = time.monotonic()
        end = started + seconds
        while (now := time.monotonic()) < end:
            try:
                message = json.loads(ws.recv(timeout=max(0.01, end - now)))
            except TimeoutError:
                break
            arrivals.append(time.monotonic())
            worker_times.append(message["values"]["time"])
            latencies.append(time.time() - message["values"]["wall_time"])
        window_s = time.monotonic() - started
    after = list(counts)
    # a viewer process that died leaves its sockets' states OPEN: they are open only while it runs
    crowd_alive = crowd is None or crowd.is_alive()
    per_socket = np.array([(a - b) / window_s for a, b in zip(after, before)])
    still_open = sum(1 for s in states if s == OPEN) if crowd_alive else 0
    receiving = int(np.count_nonzero(per_socket > 0))
    figures = {
        "operator_messages_per_s": round(len(arrivals) / window_s, 2),
        "operator_worker_rate_hz": round((len(worker_times) - 1) / (worker_times[-1] - worker_times[0]), 2)
        if len(worker_times) > 2 else 0.0,
        "operator_p50_ms": round(float(np.percentile(latencies, 50)) * 1e3, 1) if latencies else float("nan"),
        "operator_p95_ms": round(float(np.percentile(latencies, 95)) * 1e3, 1) if latencies else float("nan"),
        "operator_target_met": len(arrivals) / window_s >= OPERATOR_TARGET_HZ,
        "viewer_sockets": viewers,
        "viewer_sockets_open": still_open,
        "viewer_process_alive": crowd_alive,
        "viewer_sockets_receiving": receiving,
        "viewer_messages_per_s": round(float(per_socket.sum()), 1),
        "viewer_socket_min_per_s": round(float(per_socket.min()), 2),
        "viewer_socket_median_per_s": round(float(np.median(per_socket)), 2),
        "viewer_socket_max_per_s": round(float(per_socket.max()), 2),
        "window_s": round(window_s, 2),
        "load_average_1m": round(os.getloadavg()[0], 2),
        "load_average_5m": round(os.getloadavg()[1], 2),
        "cpu_count": os.cpu_count(),
    }
    figures["viewer_messages_floor_per_s"] = VIEWER_MESSAGES_FLOOR_PER_S
    try:
        check_viewers(figures, _failures(failures))
    except BenchmarkConditionNotMet:
        _report(figures)
        raise
    return figures


def check_viewers(figures: dict, failures: list[str] | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless all ``viewer_sockets`` were
    open at the window's end and received samples in it, ``viewer_messages_per_s`` together at
    least ``VIEWER_MESSAGES_FLOOR_PER_S``; ``failures`` (the viewer process's reports) go in the reason."""
    viewers, total = figures["viewer_sockets"], figures["viewer_messages_per_s"]
    shortfalls = [f"{figures['viewer_sockets_open']} were open at the window's end"
                  + ("" if figures.get("viewer_process_alive", True) else " (the viewer process had ended)")
                  if figures["viewer_sockets_open"] < viewers else "",
                  f"{figures['viewer_sockets_receiving']} received samples in it"
                  if figures["viewer_sockets_receiving"] < viewers else "",
                  f"they received {total} messages/s together, fewer than {VIEWER_MESSAGES_FLOOR_PER_S:g}"
                  if not total >= VIEWER_MESSAGES_FLOOR_PER_S else ""]
    if any(shortfalls) and failures:
        shortfalls.append(f"viewer failures: {failures}")
    require(shortfalls, f"the operator's figure is no evidence: of {viewers} viewer sockets", figures)


def _report(figures: dict) -> None:
    print(f"telemetry_fairness: {figures['viewer_sockets_open']} of {figures['viewer_sockets']} viewer sockets "
          f"open, {figures['viewer_sockets_receiving']} receiving ({figures['viewer_messages_per_s']} messages/s, "
          f"{figures['viewer_socket_min_per_s']}-{figures['viewer_socket_max_per_s']} per socket); operator "
          f"{figures['operator_messages_per_s']} messages/s of {OPERATOR_RATE_HZ:g} (target {OPERATOR_TARGET_HZ:g}); "
          f"load average {figures['load_average_1m']}, {figures['load_average_5m']} on {figures['cpu_count']} CPUs",
          file=sys.stderr)


def _viewers(url: str, tokens: list[str], viewers: int, states, counts, failures, stop) -> None:
    """In its own process until ``stop``: ``viewers`` sockets at ``VIEWER_RATE_HZ``, at most
    ``MAX_SOCKETS_PER_SESSION`` per token, each session from a loopback address of its own;
    ``states`` and ``counts`` (shared arrays) say which are open and how many samples each got."""
    asyncio.run(_viewers_async(url, tokens, viewers, states, counts, failures, stop))


async def _viewers_async(url: str, tokens: list[str], viewers: int, states, counts, failures, stop) -> None:
    import websockets

    subscription = json.dumps({"signals": SIGNALS, "rate_hz": VIEWER_RATE_HZ, "history_s": 0})
    opening = asyncio.Semaphore(32)          # handshakes at once

    async def viewer(k: int) -> None:
        session = k // MAX_SOCKETS_PER_SESSION
        address = f"127.0.{1 + session // 250}.{1 + session % 250}"     # one address per session
        try:
            async with opening:
                ws = await websockets.connect(url, open_timeout=30, ping_interval=None, compression=None,
                                              local_addr=(address, 0),
                                              additional_headers={"Authorization": f"Bearer {tokens[session]}"})
            async with ws:
                await ws.send(subscription)
                first = json.loads(await asyncio.wait_for(ws.recv(), 30))
                if first.get("type") != "history":
                    raise RuntimeError(f"answered {first!r:.120}")
                states[k] = OPEN
                while True:
                    await ws.recv()
                    counts[k] += 1
        except Exception as exc:  # noqa: BLE001 - any end of a viewer socket is reported
            states[k] = CLOSED
            failures.put(f"socket {k} (session {session}, {address}): {type(exc).__name__}: {exc}"[:300])

    tasks = [asyncio.create_task(viewer(k)) for k in range(viewers)]
    while not stop.is_set():
        await asyncio.sleep(0.1)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
