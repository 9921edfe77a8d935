"""Backend benchmarks for ``lbcb-om bench``.

``telemetry``: a real ``lbcb-om serve`` (backend, worker, plant) with the box
moving under the function generator; websocket clients subscribed at 20 Hz;
the latency from a sample's time in the worker (its wall clock, published in
shared memory) to its receipt by the client, with 1, 10 and 50 clients; the
worker's late ticks meanwhile against the same time with no clients; the
backend's resident memory with 50 clients; and the growth of the database
while the continuous archive records at 100 Hz, scaled to an hour.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

PASSWORD = "bench-admin-password"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


async def _clients(url: str, count: int, seconds: float) -> list[float]:
    import websockets

    latencies: list[float] = []

    async def one() -> None:
        async with websockets.connect(url, max_size=2**24) as ws:
            await ws.send(json.dumps({"signals": ["wall_time", "stroke"], "rate_hz": 20, "history_s": 0}))
            await ws.recv()                                   # the history
            end = time.time() + seconds
            while time.time() < end:
                message = json.loads(await ws.recv())
                if message.get("type") == "sample":
                    latencies.append(time.time() - message["values"]["wall_time"])

    await asyncio.gather(*(one() for _ in range(count)))
    return latencies


def telemetry(seconds: float = 10.0) -> dict:
    tmp = Path(tempfile.mkdtemp(prefix="lbcb-bench-serve-"))
    port = _free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD)
    server = subprocess.Popen([sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(tmp / "data"),
                               "--port", str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        client = _ready_client(base)
        command = _commander(client)
        client.post("/api/control/claim").raise_for_status()
        client.post("/api/runs", json={"specimen_notes": "telemetry benchmark"}).raise_for_status()
        command("auto_balance")
        _until(lambda: command("status")["balanced"])
        command("pressure", state="low")
        command("pressure", state="high")
        command("function", shape="sine", space="cartesian", amplitude=[0.002, 0, 0, 0, 0, 0],
                frequency_hz=0.2, cycles=1000)
        database = tmp / "data" / "lbcb-om.sqlite3"
        url = f"ws://127.0.0.1:{port}/ws/telemetry?token={client.headers['Authorization'][7:]}"
        figures: dict = {}
        command("reset_timing")
        db_start, t_start = _db_size(database), time.monotonic()
        time.sleep(seconds)
        figures["late_ticks_no_clients"] = command("status")["timing"]["late_ticks"]
        for count in (1, 10, 50):
            command("reset_timing")
            latencies = np.array(asyncio.run(_clients(url, count, seconds))) * 1e3
            figures[f"p50_ms_{count}"] = round(float(np.percentile(latencies, 50)), 2)
            figures[f"p95_ms_{count}"] = round(float(np.percentile(latencies, 95)), 2)
            figures[f"samples_{count}"] = int(latencies.size)
            if count == 50:
                figures["late_ticks"] = command("status")["timing"]["late_ticks"]
                figures["backend_rss_mb_50_clients"] = round(_rss_mb(server.pid), 1)
        elapsed_h = (time.monotonic() - t_start) / 3600
        figures["archive_mb_per_hour"] = round((_db_size(database) - db_start) / 1e6 / elapsed_h, 1)
        command("cancel")
        return {k: figures[k] for k in ("p50_ms_1", "p95_ms_1", "p95_ms_10", "p95_ms_50", "late_ticks",
                                        "late_ticks_no_clients", "backend_rss_mb_50_clients",
                                        "archive_mb_per_hour", "p50_ms_10", "p50_ms_50",
                                        "samples_1", "samples_10", "samples_50")}
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(tmp, ignore_errors=True)


def _db_size(path: Path) -> int:
    """The database's size once its write-ahead log is checkpointed into it."""
    import sqlite3

    with sqlite3.connect(path, timeout=10) as connection:
        connection.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    return path.stat().st_size


def _until(predicate, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("the server did not get there")
        time.sleep(0.1)


def _ready_client(base: str) -> httpx.Client:
    def healthy() -> bool:
        try:
            return httpx.get(f"{base}/api/health", timeout=2).json()["status"] == "ok"
        except httpx.HTTPError:
            return False

    _until(healthy, 60)
    client = httpx.Client(base_url=base, timeout=15)
    token = client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
    client.headers["Authorization"] = f"Bearer {token}"
    return client


def _commander(client: httpx.Client):
    def command(method: str, **params):
        response = client.post(f"/api/commands/{method}", json=params)
        response.raise_for_status()
        return response.json()["result"]
    return command


BENCHMARKS = {"telemetry": telemetry}
