"""``lbcb-om bench --only gateway``: the protocols' per-step overhead.

Both servers run on loopback in this process in front of a box on a virtual
clock: a linear spring whose step lands at once, so the ramp and the hold take
no time and what is measured is what the protocols add (parsing, mapping,
sockets, the servers' threads). The backend's internal routes and the worker are
not in these figures. A step is what a coordinator does for one integration
step:

- text (UI-SimCor, ECLabVIEW): ``propose``, ``execute`` (``Done``),
  ``get-control-point``;
- binary (OpenSees ``genericClient`` with ``AlphaOS``, DESIGN §10): 3, 13, 14,
  10, 14, 13, 3, 5 — timed from the first message to the last reply (the
  trailing 3 and 5 are answered by nobody and land in the next step's time).

The overhead of a step is its wall time minus the time spent inside the box's
``step`` (the ramp-hold). Issue 12's target: ≤ 5 ms p95.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time

import numpy as np

from backend.gateway.access import AccessPolicy, SingleController
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping
from backend.gateway.remote_box import StepResult
from backend.gateway.text_server import TextServer

#: The spring: 1 kN/mm laterally, 10 kN/mm axially, 10 kN·m/rad in rotation.
SPRING = np.diag([1.0e6, 1.0e6, 1.0e7, 1.0e4, 1.0e4, 1.0e4])
AMPLITUDE_M = 0.002
_HEADER = (2, 2, 2, 0, 1, 0, 0, 0, 2, 0, 256)
_BINARY_STEP = (3, 13, 14, 10, 14, 13, 3, 5)
_REPLYING = frozenset(range(6, 16))


class _VirtualClockBox:
    """A ``RemoteBox`` on a linear spring (displacement control only) whose ramp-hold
    takes no time; it adds up the time spent in ``step``."""

    def __init__(self):
        self.pose = np.zeros(6)
        self.step_s = 0.0

    def open(self, client: str, session: str) -> None:
        pass

    def check(self, target, modes) -> None:
        pass

    def step(self, target, modes) -> StepResult:
        start = time.perf_counter()
        self.pose = np.array(target, dtype=float)
        result = StepResult(measured=self.pose.tolist(), loads=(SPRING @ self.pose).tolist(), converged=True)
        self.step_s += time.perf_counter() - start
        return result

    def measured(self):
        return self.pose.tolist(), (SPRING @ self.pose).tolist()

    def stiffness(self):
        return SPRING.tolist()

    def hold(self, reason: str) -> None:
        pass

    def close(self) -> None:
        pass


def gateway(steps: int = 300) -> dict:
    """Per-step overhead of the text and binary protocols, ms (p50, p95)."""
    if steps < 10:
        raise ValueError("steps must be at least 10")
    text = _text_overheads(steps)
    binary = _binary_overheads(steps)
    return {"steps": steps,
            "text_overhead_p50_ms": round(float(np.percentile(text, 50)) * 1e3, 3),
            "text_overhead_p95_ms": round(float(np.percentile(text, 95)) * 1e3, 3),
            "binary_overhead_p50_ms": round(float(np.percentile(binary, 50)) * 1e3, 3),
            "binary_overhead_p95_ms": round(float(np.percentile(binary, 95)) * 1e3, 3)}


def _targets(steps: int) -> np.ndarray:
    return AMPLITUDE_M * np.sin(np.linspace(0.0, 4 * np.pi, steps))


def _binary_overheads(steps: int) -> list[float]:
    box = _VirtualClockBox()
    server = BinaryServer(SingleController(box), default_mapping(), port=0)
    server.start()
    overheads = []
    try:
        with socket.create_connection(("127.0.0.1", server.port), timeout=10.0) as sock:
            sock.sendall(struct.pack("<11i", *_HEADER))
            message = np.zeros(_HEADER[-1])
            reply = bytearray(8 * _HEADER[-1])
            for step, x in enumerate(_targets(steps)):
                start, in_box = time.perf_counter(), box.step_s
                for action in _BINARY_STEP:
                    message[0] = action
                    message[1:3] = (0.0, x) if action == 3 else (0.0, 0.0)
                    sock.sendall(message.tobytes())
                    if action in _REPLYING:
                        _read_into(sock, reply)
                overheads.append(time.perf_counter() - start - (box.step_s - in_box))
            message[0] = 99
            sock.sendall(message.tobytes())
    finally:
        server.stop()
    return overheads


def _text_overheads(steps: int) -> list[float]:
    box = _VirtualClockBox()
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, name="text-gateway-bench", daemon=True)
    thread.start()
    server = TextServer(SingleController(box), AccessPolicy(), port=0)
    port = asyncio.run_coroutine_threadsafe(server.start(), loop).result(10)
    overheads = []
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10.0) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            lines = _Lines(sock)
            lines.ask("open-session\tbench")
            for step, x in enumerate(_targets(steps)):
                start, in_box = time.perf_counter(), box.step_s
                lines.ask(f"propose\t{step}\tMDL-00-01\tx\tdisplacement\t{x:.10e}")
                lines.ask(f"execute\t{step}")
                lines.ask("get-control-point\tbench\tMDL-00-01")
                overheads.append(time.perf_counter() - start - (box.step_s - in_box))
            lines.ask("close-session\tbench")
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)
        loop.close()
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
