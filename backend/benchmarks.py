"""Backend benchmarks for ``lbcb-om bench``.

``telemetry``: a real ``lbcb-om serve`` (backend, worker, plant) with the box
moving under the function generator; websocket clients subscribed at 20 Hz,
each a viewer with a login session and a loopback address of its own;
the latency from a sample's time in the worker (its wall clock, published in
shared memory) to its receipt by the client, with 1, 10 and 50 clients; the
worker's late ticks meanwhile against the same time with no clients; the
backend's resident memory with 50 clients; and the growth of the database
while the continuous archive records at 100 Hz, scaled to an hour. A figure
"with N clients" is evidence only if all N connected, got their history and
each received at least ``TELEMETRY_RECEIVED_FLOOR`` of the samples its rate
asked (:func:`check_clients`), and the box was still moving; otherwise
:class:`BenchmarkConditionNotMet` is raised.

``estop``: a real ``lbcb-om serve``; the time from an e-stop request (REST
``POST /api/commands/estop`` and ``estop`` over ``/ws/commands``, alternately)
to the worker's ``e-stop`` phase in shared memory, read with a
``SharedStateReader``; quiet, then during a flood (another process) of failed
logins and of viewers opening telemetry with seconds of history. Each e-stop
is followed by a ``fault_reset`` (the e-stop switched pressure off) to re-arm.
A flooded figure is evidence only if the flood happened: the flood's own rates
are reported beside it, with the machine's load average and CPU count, and
below their floors (``FLOOD_*_FLOOR``) the benchmark raises
:class:`BenchmarkConditionNotMet` instead of returning.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import math
import multiprocessing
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

from control_worker.benchmark_conditions import BenchmarkConditionNotMet, below, require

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


# ---- telemetry --------------------------------------------------------------------------------------
TELEMETRY_COUNTS = (1, 10, 50)     # clients at once, one measurement each
TELEMETRY_RATE_HZ = 20.0           # what each client asks
TELEMETRY_OPEN_TIMEOUT_S = 30.0    # for a client's handshake, and again for its history
# Each client must receive at least this fraction of the samples its rate asks over the window.
# Not all of them: the hub coalesces a full queue and, while its reader wakes late, cuts the
# viewers' part of its budget (down to a tenth), so a loaded machine legitimately delivers
# fewer. Below half, though, the clients did not carry the load the figure names ("50 clients
# at 20 Hz"), and their latencies are those of a lighter load.
TELEMETRY_RECEIVED_FLOOR = 0.5


def _client_stats() -> dict:
    return {"connected": False, "history": False, "samples": 0, "error": None}


async def _clients(url: str, tokens: list[str], count: int, seconds: float,
                   rate_hz: float = TELEMETRY_RATE_HZ) -> tuple[list[float], list[dict]]:
    """``count`` telemetry clients at once, client ``i`` with ``tokens[i]`` (a login session of its
    own) from a loopback address of its own, each reading samples for ``seconds`` after its history:
    (the latencies of every sample, s; each client's :func:`_client_stats`). A client that fails
    says why in its ``error``; the others go on."""
    import websockets

    latencies: list[float] = []
    clients = [_client_stats() for _ in range(count)]
    subscription = json.dumps({"signals": ["wall_time", "stroke"], "rate_hz": rate_hz, "history_s": 0})

    async def one(slot: int) -> None:
        stats = clients[slot]
        try:
            async with websockets.connect(url, max_size=2**24, open_timeout=TELEMETRY_OPEN_TIMEOUT_S,
                                          local_addr=(_viewer_address(slot), 0),
                                          additional_headers={"Authorization": f"Bearer {tokens[slot]}"}) as ws:
                stats["connected"] = True
                await ws.send(subscription)
                first = json.loads(await asyncio.wait_for(ws.recv(), TELEMETRY_OPEN_TIMEOUT_S))
                if first.get("type") != "history":
                    raise RuntimeError(f"answered {first!r:.120}")
                stats["history"] = True
                end = time.time() + seconds
                while (left := end - time.time()) > 0:
                    try:
                        message = json.loads(await asyncio.wait_for(ws.recv(), left))
                    except TimeoutError:                       # the window ended with nothing more
                        break
                    if message.get("type") == "sample":
                        latencies.append(time.time() - message["values"]["wall_time"])
                        stats["samples"] += 1
        except Exception as exc:  # noqa: BLE001 - any end of a client is reported by the check
            stats["error"] = f"client {slot}: {type(exc).__name__}: {exc}"[:300]

    await asyncio.gather(*(one(slot) for slot in range(count)))
    return latencies, clients


def client_floor(seconds: float, rate_hz: float = TELEMETRY_RATE_HZ) -> int:
    """The fewest samples a client must receive in ``seconds`` at ``rate_hz``."""
    return math.ceil(TELEMETRY_RECEIVED_FLOOR * rate_hz * seconds)


def check_clients(count: int, clients: list[dict], seconds: float, rate_hz: float = TELEMETRY_RATE_HZ,
                  figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless all ``count`` clients
    connected, got their history and each received at least :func:`client_floor` samples."""
    floor = client_floor(seconds, rate_hz)
    connected = sum(1 for c in clients if c["connected"] and c["history"])
    short = [c for c in clients if c["samples"] < floor]
    errors = [c["error"] for c in clients if c["error"]][:3]
    require([f"{connected} of {count} connected and got their history" if connected < count
             or len(clients) < count else "",
             f"{len(short)} received fewer than {floor} samples ({TELEMETRY_RECEIVED_FLOOR:g} of "
             f"{rate_hz:g} Hz over {seconds:g} s; fewest {min(c['samples'] for c in short)})" if short else "",
             f"first errors: {errors}" if errors else ""],
            f"with {count} telemetry clients the figures are no evidence", figures)


def _check_moving(status: dict, when: str, figures: dict) -> None:
    """The box must still be under the function generator (the telemetry's load on the worker)."""
    require([f"the worker's phase was {status['phase']!r}" if status["phase"] != "function-generator" else ""],
            f"the box was not moving under the function generator {when}", figures)


@contextlib.contextmanager
def _served():
    """A ``lbcb-om serve`` on a free loopback port, in a fresh data folder: ``(base URL, process, data dir)``."""
    tmp = Path(tempfile.mkdtemp(prefix="lbcb-bench-serve-"))
    port = _free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD)
    server = subprocess.Popen([sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(tmp / "data"),
                               "--port", str(port)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        yield f"http://127.0.0.1:{port}", server, tmp / "data"
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(tmp, ignore_errors=True)


def telemetry(seconds: float = 10.0) -> dict:
    """The figures of the module docstring. Each client is a viewer with a login session of its
    own, as that many people watching would be (one session's sockets are capped at 8 and share
    150 Hz). Raises :class:`BenchmarkConditionNotMet` (:func:`check_clients`) when a count's clients
    did not all connect and receive, or when the box was not moving."""
    with _served() as (base, server, data_dir):
        client = _ready_client(base)
        command = _commander(client)
        client.post("/api/control/claim").raise_for_status()
        client.post("/api/runs", json={"specimen_notes": "telemetry benchmark"}).raise_for_status()
        tokens = _viewer_tokens(client, max(TELEMETRY_COUNTS))
        command("auto_balance")
        _until(lambda: command("status")["balanced"])
        command("pressure", state="low")
        command("pressure", state="high")
        command("function", shape="sine", space="cartesian", amplitude=[0.002, 0, 0, 0, 0, 0],
                frequency_hz=0.2, cycles=1000)
        database = data_dir / "lbcb-om.sqlite3"
        url = base.replace("http://", "ws://") + "/ws/telemetry"
        figures: dict = {"samples_floor_per_client": client_floor(seconds)}
        command("reset_timing")
        db_start, t_start = _db_size(database), time.monotonic()
        time.sleep(seconds)
        status = command("status")
        figures["late_ticks_no_clients"] = status["timing"]["late_ticks"]
        _check_moving(status, "with no clients", figures)
        for count in TELEMETRY_COUNTS:
            command("reset_timing")
            latencies, clients = asyncio.run(_clients(url, tokens, count, seconds))
            latencies_ms = np.array(latencies) * 1e3
            figures[f"p50_ms_{count}"] = _percentile(list(latencies_ms), 50)
            figures[f"p95_ms_{count}"] = _percentile(list(latencies_ms), 95)
            figures[f"samples_{count}"] = int(latencies_ms.size)
            figures[f"clients_receiving_{count}"] = sum(1 for c in clients if c["samples"] > 0)
            figures[f"min_samples_per_client_{count}"] = min(c["samples"] for c in clients)
            check_clients(count, clients, seconds, figures=figures)
            if count == max(TELEMETRY_COUNTS):
                status = command("status")
                figures["late_ticks"] = status["timing"]["late_ticks"]
                figures["backend_rss_mb_50_clients"] = round(_rss_mb(server.pid), 1)
                _check_moving(status, f"with {count} clients", figures)
        elapsed_h = (time.monotonic() - t_start) / 3600
        figures["archive_mb_per_hour"] = round((_db_size(database) - db_start) / 1e6 / elapsed_h, 1)
        command("cancel")
        first = ("p50_ms_1", "p95_ms_1", "p95_ms_10", "p95_ms_50", "late_ticks", "late_ticks_no_clients",
                 "backend_rss_mb_50_clients", "archive_mb_per_hour", "p50_ms_10", "p50_ms_50")
        return {**{k: figures[k] for k in first}, **{k: v for k, v in figures.items() if k not in first}}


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


# ---- estop ------------------------------------------------------------------------------------------
ESTOP_TIMEOUT_S = 5.0          # an e-stop not seen in shared memory by then counts as this long
REPLY_TIMEOUT_S = 10.0         # for the answers, which are not timed
QUIET_LIMIT_S = 15.0           # no more e-stops are taken after this long, quiet
FLOOD_LIMIT_S = 30.0           # and flooded (each re-arm then waits behind the logins)
# The flooded e-stops are spread over this long at least: they meet the flood's viewers in every
# phase of their cycle (opening, history, samples), and its rates are measured over many cycles.
FLOOD_SPAN_S = 10.0
FLOOD_NICE = 19                # the flood's clients stand in for other machines (see _flood)
FLOOD_RAMP_S = 2.0             # the flood runs at least this long before the flooded e-stops
FLOOD_RAMP_LIMIT_S = 30.0      # and at most this long waiting for its viewers and logins to run
WARMUP_TRIES = 4               # the REST connection's warm-up request, tried this often
WARMUP_BACK_OFF_S = 0.5        # first wait between tries, doubled after each
# The flood's floors, as fractions of what was asked; below any of them the flooded figures are refused.
FLOOD_HISTORIES_FLOOR = 0.25   # histories received per s, per viewer (each opens again after 1 s of samples)
FLOOD_LOGINS_FLOOR = 0.8       # login requests answered (any status) per s, of ``logins_per_s``
FLOOD_VIEWERS_FLOOR = 0.9      # viewers that got their history and then samples during the flooded e-stops


def estop(stops: int = 20, viewers: int = 200, logins_per_s: float = 100.0, history_s: float = 10.0) -> dict:
    """E-stop latency, request to the ``e-stop`` phase in shared memory, quiet and flooded.

    Parameters
    ----------
    stops : int
        E-stops per condition (half REST, half websocket).
    viewers : int
        Telemetry clients of the flood, each opening ``/ws/telemetry`` with
        ``history_s`` of history, reading a second of samples and opening again.
    logins_per_s : float
        Failed logins per second in the flood.
    history_s : float
        The history each flooding viewer asks for, s.

    Returns
    -------
    dict
        ``estop_p50_ms``, ``estop_p95_ms`` (quiet) and ``estop_p95_ms_flood``, REST and
        websocket together, with the per-transport p95s, the maxima, how many e-stops were
        taken, what the flood achieved meanwhile beside its floors (histories received and
        logins answered per s, the 401s, 429s and others among those answers, the viewers receiving),
        the load average before and after and the CPU count.

    Raises
    ------
    BenchmarkConditionNotMet
        The flood fell short of a floor (:func:`check_flood`), or the REST warm-up went unanswered.
    """
    from websockets.sync.client import connect

    from backend.core.config import Settings
    from control_worker.worker.shared_state import PHASE_CODES, SharedStateReader

    load_before = os.getloadavg()
    with _served() as (base, _server, data_dir):
        client = _ready_client(base)
        command = _commander(client)
        client.post("/api/control/claim").raise_for_status()
        viewer_tokens = _viewer_tokens(client, viewers)
        reader = SharedStateReader.attach(Settings(data_dir=data_dir).shm_name)
        ws_url = base.replace("http://", "ws://") + "/ws/commands"
        with connect(ws_url, open_timeout=10, ping_interval=None,
                     additional_headers={"Authorization": client.headers["Authorization"]}) as ws:
            probe = _EstopProbe(reader, PHASE_CODES["e-stop"], PHASE_CODES["idle"], base.removeprefix("http://"),
                                ws, client.headers["Authorization"], command)
            try:
                quiet = probe.measure(stops, deadline_s=QUIET_LIMIT_S)
                context = multiprocessing.get_context("spawn")
                stop_flood = context.Event()
                counts = {name: context.Value("q", 0) for name in ("histories", "logins", "logins_401",
                                                                   "logins_429", "logins_other")}
                # each viewer's samples received after its history, written by that viewer only
                samples = context.Array("q", viewers, lock=False)
                # two processes, so that neither half of the load holds the other back
                floods = [context.Process(target=_flood, args=(kind, base, viewer_tokens, logins_per_s,
                                                               history_s, stop_flood, counts, samples),
                                          daemon=True)
                          for kind in ("viewers", "logins")]
                for flood in floods:
                    flood.start()
                try:
                    _ramp(samples, counts["logins"], math.ceil(FLOOD_VIEWERS_FLOOR * viewers),
                          FLOOD_LOGINS_FLOOR * logins_per_s)
                    before = {name: value.value for name, value in counts.items()}
                    samples_before = list(samples)
                    flood_started = time.monotonic()
                    flooded = probe.measure(stops, deadline_s=FLOOD_LIMIT_S, span_s=FLOOD_SPAN_S)
                    flood_s = time.monotonic() - flood_started
                    got = {name: value.value - before[name] for name, value in counts.items()}
                    receiving = sum(now > then for now, then in zip(list(samples), samples_before))
                finally:
                    stop_flood.set()
                    for flood in floods:
                        flood.join(10)
                        if flood.is_alive():
                            flood.kill()
            finally:
                reader.close()
    figures = {"estop_p50_ms": _percentile(quiet["all"], 50), "estop_p95_ms": _percentile(quiet["all"], 95),
               "estop_p95_ms_flood": _percentile(flooded["all"], 95),
               "estop_p50_ms_flood": _percentile(flooded["all"], 50),
               "estop_max_ms": _percentile(quiet["all"], 100), "estop_max_ms_flood": _percentile(flooded["all"], 100),
               "estop_p95_ms_rest": _percentile(quiet["rest"], 95), "estop_p95_ms_ws": _percentile(quiet["ws"], 95),
               "estop_p95_ms_flood_rest": _percentile(flooded["rest"], 95),
               "estop_p95_ms_flood_ws": _percentile(flooded["ws"], 95),
               "stops": len(quiet["all"]), "stops_flood": len(flooded["all"]),
               "flood_viewers": viewers, "flood_logins_per_s": logins_per_s}
    # what the flood achieved while the flooded e-stops were taken, each beside its floor
    achieved = {"histories_per_s": round(got["histories"] / flood_s, 1),
                "logins_answered_per_s": round(got["logins"] / flood_s, 1),
                "viewers_receiving": receiving}
    floors = flood_floors(viewers, logins_per_s)
    for name, value in achieved.items():
        figures[f"flood_{name}"] = value
        figures[f"flood_{name}_floor"] = floors[name]
    figures.update({"flood_logins_401": got["logins_401"], "flood_logins_429": got["logins_429"],
                    "flood_logins_other": got["logins_other"],
                    "flood_s": round(flood_s, 1),
                    "load_average_before": [round(x, 2) for x in load_before],
                    "load_average_after": [round(x, 2) for x in os.getloadavg()],
                    "cpu_count": os.cpu_count()})
    check_flood(achieved, floors, figures)
    return figures


def flood_floors(viewers: int, logins_per_s: float) -> dict[str, float]:
    """The least the estop flood must achieve for ``viewers`` viewers and ``logins_per_s`` logins a second."""
    return {"histories_per_s": round(FLOOD_HISTORIES_FLOOR * viewers, 1),
            "logins_answered_per_s": round(FLOOD_LOGINS_FLOOR * logins_per_s, 1),
            "viewers_receiving": math.ceil(FLOOD_VIEWERS_FLOOR * viewers)}


def check_flood(achieved: dict[str, float], floors: dict[str, float], figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) naming each ``achieved`` rate below its floor."""
    require(below(achieved, floors), "the flood fell short of its floors, so the flooded e-stop figures are "
            "no evidence", figures)                            # NaN is short too


def _ramp(samples, logins, viewers_floor: int, logins_floor_per_s: float) -> None:
    """Wait ``FLOOD_RAMP_S``, then until ``viewers_floor`` viewers receive samples and the logins of the
    last second were answered at ``logins_floor_per_s`` (at most ``FLOOD_RAMP_LIMIT_S`` in all: a flood
    short of that is refused afterwards). The first logins of a flood are hashed and audited, as for
    any address within its allowance; the figures are taken once the flood runs as it then keeps on."""
    time.sleep(FLOOD_RAMP_S)
    deadline = time.monotonic() + FLOOD_RAMP_LIMIT_S - FLOOD_RAMP_S
    answered = logins.value
    while time.monotonic() < deadline:
        time.sleep(1.0)
        rate, answered = logins.value - answered, logins.value
        if sum(n > 0 for n in samples) >= viewers_floor and rate >= logins_floor_per_s:
            return


def _percentile(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 2) if values else float("nan")


def _viewer_tokens(client: httpx.Client, count: int) -> list[str]:
    """``count`` login sessions of a new viewer account: one per flooding viewer, as that many people
    watching would have (the telemetry hub shares its budget, and counts watchers, by session)."""
    from concurrent.futures import ThreadPoolExecutor

    password = "bench-viewer-password"
    client.post("/api/users", json={"username": "bench-viewer", "password": password,
                                    "role": "viewer"}).raise_for_status()

    def login(_) -> str:
        response = httpx.post(f"{client.base_url}/api/auth/login", json={"username": "bench-viewer",
                                                                         "password": password}, timeout=30)
        response.raise_for_status()
        return response.json()["token"]

    with ThreadPoolExecutor(4) as pool:                   # each login hashes the password (tens of ms)
        return list(pool.map(login, range(count)))


class _EstopProbe:
    """Sends e-stops alternately over REST and the websocket and times each to the phase change."""

    def __init__(self, reader, estop_code: int, idle_code: int, host: str, ws, authorization: str, command):
        self.reader, self.estop_code, self.idle_code = reader, estop_code, idle_code
        self.host, self.ws, self.authorization, self.command = host, ws, authorization, command
        self._ids = iter(range(1, 1 << 30))

    def _phase(self) -> int:
        return int(self.reader.snapshot()["phase"])

    def _wait_phase(self, code: int, timeout_s: float) -> float:
        """Monotonic time the phase was seen at ``code``; ``inf`` if not within ``timeout_s``."""
        deadline = time.perf_counter() + timeout_s
        while (now := time.perf_counter()) < deadline:
            if self._phase() == code:
                return now
            time.sleep(0.0002)
        return float("inf")

    def _warm_connection(self) -> http.client.HTTPConnection:
        """A REST connection accepted and kept alive by a first request (not part of the time); the
        request is tried ``WARMUP_TRIES`` times, a busy server may leave one unanswered."""
        for attempt in range(WARMUP_TRIES):
            if attempt:
                time.sleep(WARMUP_BACK_OFF_S * 2 ** (attempt - 1))
            rest = http.client.HTTPConnection(self.host, timeout=REPLY_TIMEOUT_S)
            try:
                rest.request("GET", "/api/no-such-page")
                rest.getresponse().read()
                return rest
            except (OSError, http.client.HTTPException) as exc:    # TimeoutError is an OSError
                rest.close()
                failure = exc
        raise BenchmarkConditionNotMet(
            f"the REST warm-up request to {self.host} failed {WARMUP_TRIES} times (each waited up to "
            f"{REPLY_TIMEOUT_S:g} s; last: {failure!r}): no e-stop could be timed") from failure

    def _one(self, transport: str) -> float:
        """Milliseconds from the request to the e-stop phase (``ESTOP_TIMEOUT_S`` if never)."""
        if transport == "rest":
            rest = self._warm_connection()
        request_id = next(self._ids)
        started = time.perf_counter()
        if transport == "rest":
            rest.request("POST", "/api/commands/estop", headers={"Authorization": self.authorization,
                                                                 "Content-Length": "0"})
        else:
            self.ws.send(json.dumps({"jsonrpc": "2.0", "id": request_id, "method": "estop"}))
        seen = self._wait_phase(self.estop_code, ESTOP_TIMEOUT_S)
        if transport == "rest":
            rest.getresponse().read()
            rest.close()
        else:
            while json.loads(self.ws.recv(timeout=REPLY_TIMEOUT_S)).get("id") != request_id:
                pass                                # a late answer to an earlier e-stop
        return min(seen - started, ESTOP_TIMEOUT_S) * 1e3

    def _rearm(self) -> None:
        self.command("fault_reset")             # the e-stop switched pressure off
        if self._wait_phase(self.idle_code, 10.0) == float("inf"):
            raise TimeoutError("the worker did not come back to idle after fault_reset")

    def measure(self, stops: int, deadline_s: float, span_s: float = 0.0) -> dict[str, list[float]]:
        """``stops`` e-stops, spread evenly over ``span_s`` at least, none begun after ``deadline_s``."""
        times: dict[str, list[float]] = {"rest": [], "ws": [], "all": []}
        started = time.monotonic()
        end = started + deadline_s
        for n in range(stops):
            if time.monotonic() > end:
                break
            transport = "rest" if n % 2 == 0 else "ws"
            elapsed = self._one(transport)
            times[transport].append(elapsed)
            times["all"].append(elapsed)
            self._rearm()
            time.sleep(max(0.05, started + (n + 1) * span_s / stops - time.monotonic()))
        return times


# The flood comes from loopback addresses of its own, as from other machines: each viewer from
# one (people watching from their own PCs), the failed logins from another (one guesser), and
# the e-stops from 127.0.0.1; so a per-address limit of the server meets the load as it would.
LOGIN_FLOOD_ADDRESS = "127.0.0.2"
LOGIN_FLOOD_CONNECTIONS = 50   # enough for 100 logins a second answered within half a second


def _viewer_address(slot: int) -> str:
    """Flooding viewer ``slot``'s own loopback address: 127.0.1.1, 127.0.1.2, ..., 127.0.2.1, ..."""
    return f"127.0.{1 + slot // 250}.{1 + slot % 250}"


def _flood(kind: str, base: str, viewer_tokens: list[str], logins_per_s: float, history_s: float,
           stop, counts: dict, samples) -> None:
    """In its own process, until ``stop``: ``kind`` "logins", failed logins at ``logins_per_s``, or
    "viewers", a telemetry client with history for each of ``viewer_tokens``. ``counts`` (shared values) counts the
    histories received and the logins answered (any status; the 401s, 429s and others also apart);
    ``samples[i]`` (shared) the samples viewer ``i`` received after a history.

    At the lowest CPU priority (``FLOOD_NICE``): a lab's viewers browse from
    machines of their own, so their clients' work must not take the server's
    cores from it here; the server still has to carry everything they send,
    and what they achieved is checked against the floors."""
    os.nice(FLOOD_NICE)
    asyncio.run(_flood_async(kind, base, viewer_tokens, logins_per_s, history_s, stop, counts, samples))


async def _flood_async(kind: str, base: str, viewer_tokens: list[str], logins_per_s: float,
                       history_s: float, stop, counts: dict, samples) -> None:
    import websockets

    url = base.replace("http://", "ws://") + "/ws/telemetry"
    headers = [{"Authorization": f"Bearer {token}"} for token in viewer_tokens]
    subscription = json.dumps({"rate_hz": 20, "history_s": history_s})

    async def viewer(slot: int) -> None:
        while not stop.is_set():
            try:
                async with websockets.connect(url, max_size=None, additional_headers=headers[slot],
                                              open_timeout=10, local_addr=(_viewer_address(slot), 0)) as ws:
                    await ws.send(subscription)
                    # a message's start says what it is: no need to parse a history
                    if '"history"' in (await ws.recv())[:40]:    # the history (or a refusal, then the close)
                        counts["histories"].value += 1
                    end = time.monotonic() + 1.0
                    while time.monotonic() < end and not stop.is_set():
                        if '"sample"' in (await asyncio.wait_for(ws.recv(), 2.0))[:40]:    # only after a history
                            samples[slot] += 1
            except (OSError, TimeoutError, websockets.exceptions.WebSocketException):
                await asyncio.sleep(0.5)                        # refused or busy: open again a little later

    async def failed_login(http: httpx.AsyncClient, n: int) -> None:
        with contextlib.suppress(httpx.HTTPError):
            response = await http.post("/api/auth/login", json={"username": f"flood-{n % 50}",
                                                                "password": "not-the-password"})
            counts["logins"].value += 1                        # refused or slowed down, it was answered
            status = response.status_code
            counts[f"logins_{status}" if status in (401, 429) else "logins_other"].value += 1

    async def logins(http: httpx.AsyncClient) -> None:
        pending: set[asyncio.Task] = set()
        n, started = 0, time.monotonic()
        while not stop.is_set():
            n += 1
            if len(pending) < 1000:
                task = asyncio.create_task(failed_login(http, n))
                pending.add(task)
                task.add_done_callback(pending.discard)
            await asyncio.sleep(max(0.0, started + n / logins_per_s - time.monotonic()))
        for task in pending:
            task.cancel()
        await asyncio.gather(*pending, return_exceptions=True)

    if kind == "logins":
        transport = httpx.AsyncHTTPTransport(local_address=LOGIN_FLOOD_ADDRESS,
                                             limits=httpx.Limits(max_connections=LOGIN_FLOOD_CONNECTIONS))
        async with httpx.AsyncClient(base_url=base, timeout=30, transport=transport) as http:
            await logins(http)
        return
    tasks = [asyncio.create_task(viewer(slot)) for slot in range(len(headers))]
    while not stop.is_set():
        await asyncio.sleep(0.1)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)


BENCHMARKS = {"telemetry": telemetry, "estop": estop}
