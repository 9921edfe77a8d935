"""``lbcb-om bench --only gateway``: the protocols' per-step overhead.

A step is what a coordinator does for one integration step:

- text (UI-SimCor, ECLabVIEW): ``propose``, ``execute`` (``Done``),
  ``get-control-point``;
- binary (OpenSees ``genericClient`` with ``AlphaOS``, DESIGN §10): 3, 13, 14,
  10, 14, 13, 3, 5 — timed from the first message to the last reply (the
  trailing 3 and 5 are answered by nobody and land in the next step's time).

Two sets of figures:

- ``text_overhead_*``, ``binary_overhead_*`` (the gateway's overhead keys, target ≤ 5 ms
  p95): the whole path, a real ``lbcb-om serve --clock virtual`` with its
  gateway process, backend and worker, a bare box and a short ramp
  (:data:`RAMP_TIME_S` of virtual time, no hold). Each step's time at the
  client less the wall-clock time its motion took in the worker (the journal
  record's ``wall_s``, from the tick the step started to the tick it ended):
  what the step costs beyond its ramp and hold. Work the path does while the
  box moves (the audit row's fsync'd commit, the worker's reply) is hidden
  behind the motion, as behind any real ramp; ``*_step_p50_ms`` and
  ``motion_p50_ms`` give the two terms.
- ``*_overhead_loaded_*``, ``*_step_loaded_*``, ``motion_loaded_p50_ms``: the same sessions
  again on the same served box while :data:`LOAD_PROCESSES` processes spin at nice 0
  (:class:`CpuLoad`); the load is stated beside them (``load_processes``, ``load_nice``,
  ``load_cpus_busy``: the CPUs they kept busy, ``load_runnable_mean``: the machine's run
  queue, sampled, ``load_average_loaded``) and :func:`check_load` refuses the figures if it
  did not happen. ``served_scheduling`` is how the kernel schedules the served processes
  (``backend.core.scheduling`` raises the gateway and the backend where permitted).
- ``*_protocol_*``: both servers in this process in front of a box whose step
  lands at once, so only what the protocols add (parsing, mapping, sockets,
  threads) is measured; the time inside the box's ``step`` is subtracted.

Each set's percentiles are "over ``steps`` steps" only if the steps were made
(:func:`check_steps`): each of the four sessions (text and binary, served and
alone) completed every step asked and each step reached the box (the served
box's journal stored one moving step per step, the instant box was stepped
once per step); otherwise :class:`BenchmarkConditionNotMet` is raised. The
benchmark has one client per protocol at a time, none concurrent. The served backend
starts at nice 0 whatever the benchmark runs at: the figures are of its default priority.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sqlite3
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from backend.gateway.access import AccessPolicy, SingleController
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping
from backend.gateway.remote_box import StepResult
from backend.gateway.text_server import TextServer
from backend.core.config import Settings
from control_worker.benchmark_conditions import require
from backend.runtime.supervisor import WorkerSupervisor
from control_worker.processes import terminate
from control_worker.simulation.plant_process import stop as stop_plant

#: The spring: 1 kN/mm laterally, 10 kN/mm axially, 10 kN·m/rad in rotation.
SPRING = np.diag([1.0e6, 1.0e6, 1.0e7, 1.0e4, 1.0e4, 1.0e4])
AMPLITUDE_M = 0.002
#: The served box's ramp, s of virtual time: far shorter than a test's (the default is 3 s),
#: long enough that the audit row's commit (an fsync: ~1-2 ms of wall time here) is over before
#: the motion ends, as it is behind any real ramp.
RAMP_TIME_S = 0.1
_HEADER = (2, 2, 2, 0, 1, 0, 0, 0, 2, 0, 256)
_BINARY_STEP = (3, 13, 14, 10, 14, 13, 3, 5)
_REPLYING = frozenset(range(6, 16))

#: The load of the loaded figures: this many processes that only spin, at nice 0 (the
#: default priority), each until the benchmark ends them, it ends or :data:`LOAD_MAX_S` passed.
LOAD_PROCESSES = 4
LOAD_MAX_S = 600.0
#: The loaded figures count if, over the loaded sessions, the spinning processes used at least
#: this fraction of min(LOAD_PROCESSES, CPUs) (they ran: the served stack and the machine's other
#: work take the rest) and the machine's run queue held on average at least LOAD_PROCESSES
#: runnable tasks (sampled every LOAD_SAMPLE_S).
LOAD_BUSY_FLOOR = 0.1
LOAD_SAMPLE_S = 0.1
_SPIN = ("import os, time\nparent, end = os.getppid(), time.monotonic() + {limit}\n"
         "while time.monotonic() < end and os.getppid() == parent:\n    pass\n")


class _VirtualClockBox:
    """A ``RemoteBox`` on a linear spring (displacement control only) whose ramp-hold
    takes no time; it adds up the time spent in ``step``."""

    def __init__(self):
        self.pose = np.zeros(6)
        self.step_s = 0.0
        self.steps = 0                  # calls of step: each protocol step must reach the box

    def open(self, client: str, session: str) -> None:
        pass

    def check(self, target, modes) -> None:
        pass

    def step(self, target, modes) -> StepResult:
        start = time.perf_counter()
        self.pose = np.array(target, dtype=float)
        result = StepResult(measured=self.pose.tolist(), loads=(SPRING @ self.pose).tolist(), converged=True)
        self.step_s += time.perf_counter() - start
        self.steps += 1
        return result

    def measured(self):
        return self.pose.tolist(), (SPRING @ self.pose).tolist()

    def stiffness(self):
        return SPRING.tolist()

    def hold(self, reason: str) -> None:
        pass

    def close(self) -> None:
        pass


def check_steps(session: str, asked: int, completed: int, reached: int | None = None,
                figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless ``session`` completed all
    ``asked`` steps and (``reached``, if given) that many reached the box."""
    require([f"{completed} of {asked} steps completed" if completed != asked else "",
             f"{reached} of {asked} steps reached the box" if reached is not None and reached < asked else ""],
            f"the gateway's {session} figures are not over {asked} steps", figures)


def gateway(steps: int = 300, load_processes: int = LOAD_PROCESSES) -> dict:
    """Per-step overhead of the text and binary protocols, ms (p50, p95), through
    the whole stack, quiet and under ``load_processes`` busy processes (:class:`CpuLoad`),
    and for the protocol layers alone; :func:`check_steps` for each session, :func:`check_load`
    for the loaded ones."""
    if steps < 10:
        raise ValueError("steps must be at least 10")
    if load_processes < 1:
        raise ValueError("load_processes must be at least 1")
    figures = {"steps": steps}
    with _ServedBox() as served:
        figures["served_scheduling"] = served.scheduling()
        figures.update(_served_figures(served, steps, "", figures))
        with CpuLoad(load_processes) as load:
            loaded = _served_figures(served, steps, "_loaded", figures)
            load_figures = load.figures()
        figures.update(loaded)
        figures.update(load_figures)
        check_load(load_figures, figures)
    box = _VirtualClockBox()
    text_protocol = _text_overheads(steps, box)
    check_steps("text (protocol)", steps, len(text_protocol), box.steps, figures)
    box.steps = 0
    binary_protocol = _binary_overheads(steps, box)
    check_steps("binary (protocol)", steps, len(binary_protocol), box.steps, figures)
    figures.update(_percentiles("protocol", text_protocol, binary_protocol))
    return figures


def _served_figures(served: "_ServedBox", steps: int, suffix: str, figures: dict) -> dict:
    """The served box's text and binary sessions of ``steps`` steps each: the ``overhead`` and
    ``step`` percentiles and ``motion_p50_ms``, each key ending in ``suffix`` before ``_ms``."""
    condition = " under load" if suffix else ""
    text_steps = served.text_steps(steps)
    check_steps(f"text (served{condition})", steps, len(text_steps), figures=figures)
    text_motions = served.motions(steps, f"text (served{condition})", figures)
    binary_steps = served.binary_steps(steps)
    check_steps(f"binary (served{condition})", steps, len(binary_steps), figures=figures)
    binary_motions = served.motions(steps, f"binary (served{condition})", figures)
    served_figures = {**_percentiles(f"overhead{suffix}", list(np.subtract(text_steps, text_motions)),
                                     list(np.subtract(binary_steps, binary_motions))),
                      **_percentiles(f"step{suffix}", text_steps, binary_steps)}
    served_figures[f"motion{suffix}_p50_ms"] = round(float(np.median(text_motions + binary_motions)) * 1e3, 3)
    return served_figures


def _at_nice_zero() -> None:
    """In the child before exec: nice 0 whatever the bench runs at (refused above it without the
    privilege: the load is then weaker, and :func:`check_load` says so if too weak)."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 0)
    except OSError:
        pass


def _cpu_s(pid: int) -> float:
    """User and system CPU time of process ``pid``, s (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class CpuLoad:
    """``processes`` processes that spin at nice 0 while the block runs, each ending by itself
    should the block never end (its parent gone, or after :data:`LOAD_MAX_S`); :meth:`figures`
    says how much CPU they got. Stopped (killed) on exit."""

    def __init__(self, processes: int):
        self.processes = processes
        self.children: list[subprocess.Popen] = []
        self.runnable: list[int] = []
        self._stopping = threading.Event()
        self._sampler = threading.Thread(target=self._sample, name="load-sampler", daemon=True)

    def __enter__(self):
        code = _SPIN.format(limit=LOAD_MAX_S)
        try:
            for _ in range(self.processes):
                self.children.append(subprocess.Popen([sys.executable, "-c", code], preexec_fn=_at_nice_zero,
                                                      stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        self.started = time.monotonic()
        self.cpu_at_start = sum(_cpu_s(child.pid) for child in self.children)
        self._sampler.start()
        return self

    def _sample(self) -> None:
        while not self._stopping.wait(LOAD_SAMPLE_S):
            self.runnable.append(_runnable())

    def figures(self) -> dict:
        """``load_processes``, their ``load_nice``, ``load_window_s`` (since the block began),
        ``load_cpus_busy`` (CPU s they got per s of it), ``load_runnable_mean`` (the machine's
        runnable tasks, sampled), ``load_average_loaded`` (1, 5, 15 min, as the loaded sessions end)."""
        window_s = time.monotonic() - self.started
        cpu_s = sum(_cpu_s(child.pid) for child in self.children) - self.cpu_at_start
        nice = sorted({_nice(child.pid) for child in self.children})
        return {"load_processes": self.processes, "load_nice": nice[0] if len(nice) == 1 else nice,
                "load_window_s": round(window_s, 1), "load_cpus_busy": round(cpu_s / window_s, 2),
                "load_runnable_mean": round(float(np.mean(self.runnable)), 1) if self.runnable else 0.0,
                "load_average_loaded": [round(x, 2) for x in os.getloadavg()]}

    def __exit__(self, *exc) -> None:
        self._stopping.set()
        if self._sampler.is_alive():
            self._sampler.join()
        for child in self.children:
            child.kill()
        for child in self.children:
            child.wait(timeout=10)


def _runnable() -> int:
    """The machine's runnable tasks now (``procs_running`` of /proc/stat)."""
    for line in Path("/proc/stat").read_text().splitlines():
        if line.startswith("procs_running "):
            return int(line.split()[1])
    return 0


def _nice(pid: int) -> int | None:
    """Process ``pid``'s niceness (None once it is gone)."""
    try:
        return os.getpriority(os.PRIO_PROCESS, pid)
    except OSError:
        return None


def check_load(load: dict, figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless, through the loaded
    sessions, the spinning processes kept at least ``LOAD_BUSY_FLOOR`` of min(their count, the
    CPUs) busy and the run queue held at least as many runnable tasks as they are, on average."""
    floor = round(LOAD_BUSY_FLOOR * min(load["load_processes"], os.cpu_count() or 1), 2)
    require([f"the {load['load_processes']} spinning processes kept {load['load_cpus_busy']} CPUs busy, "
             f"fewer than {floor}" if not load["load_cpus_busy"] >= floor else "",
             f"{load['load_runnable_mean']} tasks runnable on average, fewer than {load['load_processes']}"
             if not load["load_runnable_mean"] >= load["load_processes"] else ""],
            "the gateway's loaded figures are not of a loaded machine", figures)


def _percentiles(name: str, text: list[float], binary: list[float]) -> dict:
    return {f"text_{name}_p50_ms": round(float(np.percentile(text, 50)) * 1e3, 3),
            f"text_{name}_p95_ms": round(float(np.percentile(text, 95)) * 1e3, 3),
            f"binary_{name}_p50_ms": round(float(np.percentile(binary, 50)) * 1e3, 3),
            f"binary_{name}_p95_ms": round(float(np.percentile(binary, 95)) * 1e3, 3)}


class _ServedBox:
    """``lbcb-om serve --clock virtual --remote-control`` on free loopback ports with
    a bare box and a :data:`RAMP_TIME_S` ramp, pressure high; its worker and plant are
    stopped on exit (they outlive serve by design). :meth:`motions` reads what each step's
    motion took from the database the backend stores the steps in."""

    PASSWORD = "gateway-bench-password"
    #: Further ``serve`` options (e.g. ``--openfresco-map FILE``).
    ARGS: tuple[str, ...] = ()
    CONFIG = {"hardware": {"kind": "simulated", "specimen": {"kind": "none"}},
              "ramp_hold": {"ramp_time_s": RAMP_TIME_S, "hold_time_s": 0.0, "tolerance_m": [5e-5] * 6,
                            "settle_window": 2},
              # what getTangentStiff reports (a bare box has nothing to measure)
              "mixed_mode": {"initial_stiffness": SPRING.tolist()}}

    def __enter__(self):
        self.tmp = Path(tempfile.mkdtemp(prefix="lbcb-gateway-bench-"))
        self.settings = Settings(data_dir=self.tmp / "data")
        self.settings.data_dir.mkdir(parents=True)
        self.settings.worker_config_path.write_text(json.dumps(self.CONFIG))
        self.port, self.text_port, self.binary_port = (_free_port() for _ in range(3))
        env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=self.PASSWORD,
                   LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
        self.log = open(self.tmp / "serve.log", "wb")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(self.settings.data_dir),
             "--port", str(self.port), "--clock", "virtual", "--remote-control",
             "--gateway-port", str(self.text_port), "--openfresco-port", str(self.binary_port),
             *self.ARGS],
            env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
            preexec_fn=_at_nice_zero)            # the figures are of a backend at its default priority
        try:
            self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=30)
            self._until(lambda: (lambda h: h["status"] == "ok" and h["gateway"]["state"] == "running")(
                self.http.get("/api/health").json()))
            token = self.http.post("/api/auth/login", json={"username": "admin", "password": self.PASSWORD})
            self.http.headers["Authorization"] = f"Bearer {token.json()['token']}"
            self.http.post("/api/control/claim").raise_for_status()
            self._command("auto_balance")
            self._until(lambda: self._command("status")["balanced"])
            self._command("pressure", state="low")
            self._command("pressure", state="high")
            self.http.post("/api/control/release").raise_for_status()
            self._seen_seq = max((seq for seq, _record in self._stored_steps(0)), default=0)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc) -> None:
        terminate(self.process, timeout_s=30)
        supervisor = WorkerSupervisor(self.settings)
        pid = supervisor._running_worker()
        if pid is not None:
            os.kill(pid, signal.SIGTERM)
        stop_plant(supervisor.plant_link)
        self.log.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    def scheduling(self) -> dict:
        """How the served processes are scheduled, as the kernel has it: ``serve``, its
        ``gateway`` and its ``worker`` (policy and priority, or nice)."""
        supervisor = WorkerSupervisor(self.settings)
        pids = {"serve": self.process.pid, "gateway": self.http.get("/api/health").json()["gateway"].get("pid"),
                "worker": supervisor._running_worker()}
        return {name: _policy(pid) for name, pid in pids.items()}

    def _command(self, method: str, **params):
        response = self.http.post(f"/api/commands/{method}", json=params)
        if response.status_code != 200:
            raise RuntimeError(f"{method}: {response.status_code} {response.text}")
        return response.json()["result"]

    def _until(self, predicate, timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and self.process.poll() is None:
            try:
                if predicate():
                    return
            except (httpx.HTTPError, KeyError, RuntimeError):
                pass
            time.sleep(0.2)
        self.log.flush()
        tail = (self.tmp / "serve.log").read_text(errors="replace")[-1500:]
        raise RuntimeError(f"the served box never got ready:\n{tail}")

    def _stored_steps(self, after_seq: int) -> list[tuple[int, dict]]:
        with sqlite3.connect(f"file:{self.settings.database_path}?mode=ro", uri=True) as db:
            rows = db.execute("SELECT journal_seq, record FROM steps WHERE journal_seq > ? ORDER BY journal_seq",
                              (after_seq,)).fetchall()
        return [(seq, json.loads(record)) for seq, record in rows]

    def motions(self, count: int, session: str = "served", figures: dict | None = None,
                timeout_s: float = 60.0) -> list[float]:
        """The wall-clock time each of the next ``count`` steps moved, s, once stored; fewer or more
        stored, or one that did not move, raise :class:`BenchmarkConditionNotMet` (with ``figures``)."""
        deadline = time.monotonic() + timeout_s
        while len(stored := self._stored_steps(self._seen_seq)) < count:
            if time.monotonic() > deadline:
                break
            time.sleep(0.1)
        if stored:
            self._seen_seq = stored[-1][0]
        unmoved = sum(1 for _seq, record in stored if not record.get("wall_s", 0) > 0)
        require([f"{len(stored)} of {count} steps stored within {timeout_s:g} s" if len(stored) < count else "",
                 f"{len(stored)} steps stored where {count} were made" if len(stored) > count else "",
                 f"{unmoved} stored steps took no time in the worker (no motion)" if unmoved else ""],
                f"the gateway's {session} figures are not over {count} steps that moved the box", figures)
        return [record["wall_s"] for _seq, record in stored]

    def text_steps(self, steps: int) -> list[float]:
        with socket.create_connection(("127.0.0.1", self.text_port), timeout=60.0) as sock:
            return _text_session(sock, steps, None)

    def binary_steps(self, steps: int) -> list[float]:
        with socket.create_connection(("127.0.0.1", self.binary_port), timeout=60.0) as sock:
            return _binary_session(sock, steps, None)


def _policy(pid: int | None) -> str:
    """``"SCHED_FIFO 20"``, or ``"nice -10"`` (normal scheduling), for process ``pid``."""
    if pid is None:
        return "not running"
    try:
        policy = os.sched_getscheduler(pid)
        if policy == os.SCHED_FIFO:
            return f"SCHED_FIFO {os.sched_getparam(pid).sched_priority}"
        return f"nice {os.getpriority(os.PRIO_PROCESS, pid)}"
    except OSError:
        return "gone"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _targets(steps: int) -> np.ndarray:
    """Two sine cycles sampled off their symmetry points, so that every step moves: no
    target is zero (the pose the session opened at) or equal to the one before (around a
    peak, samples placed symmetrically would be; a binary trial equal to the last one
    executed does not move the box)."""
    return AMPLITUDE_M * np.sin(4 * np.pi * (np.arange(steps) + 0.3) / steps)


def _binary_overheads(steps: int, box: _VirtualClockBox) -> list[float]:
    server = BinaryServer(SingleController(box), default_mapping(), port=0)
    server.start()
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10.0) as sock:
            return _binary_session(sock, steps, box)
    finally:
        server.stop()


def _binary_session(sock: socket.socket, steps: int, box: _VirtualClockBox | None) -> list[float]:
    """genericClient's steps over ``sock``; the time in ``box.step`` subtracted if given."""
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.sendall(struct.pack("<11i", *_HEADER))
    message = np.zeros(_HEADER[-1])
    reply = bytearray(8 * _HEADER[-1])
    overheads = []
    for x in _targets(steps):
        start, in_box = time.perf_counter(), box.step_s if box else 0.0
        for action in _BINARY_STEP:
            message[0] = action
            message[1:3] = (0.0, x) if action == 3 else (0.0, 0.0)
            sock.sendall(message.tobytes())
            if action in _REPLYING:
                _read_into(sock, reply)
        overheads.append(time.perf_counter() - start - ((box.step_s - in_box) if box else 0.0))
    message[0] = 99
    sock.sendall(message.tobytes())
    return overheads


def _text_overheads(steps: int, box: _VirtualClockBox) -> list[float]:
    server = TextServer(SingleController(box), AccessPolicy(), port=0)
    port = server.start()
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10.0) as sock:
            return _text_session(sock, steps, box)
    finally:
        server.stop()


def _text_session(sock: socket.socket, steps: int, box: _VirtualClockBox | None) -> list[float]:
    """UI-SimCor's steps over ``sock``; the time in ``box.step`` subtracted if given."""
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    lines = _Lines(sock)
    lines.ask("open-session\tbench")
    overheads = []
    for step, x in enumerate(_targets(steps)):
        start, in_box = time.perf_counter(), box.step_s if box else 0.0
        lines.ask(f"propose\t{step}\tMDL-00-01\tx\tdisplacement\t{x:.10e}")
        lines.ask(f"execute\t{step}")
        lines.ask("get-control-point\tbench\tMDL-00-01")
        overheads.append(time.perf_counter() - start - ((box.step_s - in_box) if box else 0.0))
    lines.ask("close-session\tbench")
    return overheads


class _Lines:
    """Blocking line exchange; a reply that is not OK stops the benchmark."""

    def __init__(self, sock: socket.socket):
        self.sock, self.buffer = sock, b""

    def ask(self, line: str) -> str:
        self.sock.sendall(line.encode() + b"\r\n")
        while b"\n" not in self.buffer:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise ConnectionError("the text gateway closed the connection")
            self.buffer += chunk
        reply, self.buffer = self.buffer.split(b"\n", 1)
        reply = reply.decode().rstrip("\r")
        if not reply.startswith("OK"):
            raise RuntimeError(f"text gateway refused {line!r}: {reply}")
        return reply


def _read_into(sock: socket.socket, buffer: bytearray) -> None:
    view, got = memoryview(buffer), 0
    while got < len(buffer):
        count = sock.recv_into(view[got:])
        if count == 0:
            raise ConnectionError("the binary gateway closed the connection")
        got += count
