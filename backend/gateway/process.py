"""The gateway process and its supervision by the backend (DESIGN §2; report §5.4.3).

``main`` is the process: the text server (``--gateway-port``, DESIGN §7A) and the
binary server (``--openfresco-port``, §7B) on ``--host`` (loopback by default),
both in front of one ``SingleController`` over the ``BackendRemoteBox`` (the
backend's gateway link, ``--backend-link``, with the per-start token from the
environment variable ``LBCB_OM_GATEWAY_TOKEN``: never on the command line, which
``ps`` shows). It asks the backend for the station's boxes once at its start (a
backend that does not answer ends the start: the supervisor starts it again). Every second it reports its open connections to the backend, for
``/api/health``.
It runs at ``SCHED_FIFO`` below the worker's loop and channel, else at a niceness 10 lower,
else normally, as permitted (``backend.core.scheduling``).
SIGTERM stops it with status 0 (the open sessions end: the box holds), and so
does the death of the backend that started it (a restarted backend starts its own).

``GatewaySupervisor`` runs in the backend: it starts the process, restarts it after
a back-off whenever it exits other than by ``stop`` (a crash, a ``kill -9``), and
reports its state, restarts and last error.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from backend.core import scheduling
from control_worker.processes import terminate

log = logging.getLogger(__name__)

TOKEN_VARIABLE = "LBCB_OM_GATEWAY_TOKEN"
API_KEY_VARIABLE = "LBCB_OM_GATEWAY_API_KEY"
REPORT_PERIOD_S = 1.0
RESTART_BACKOFF_S = 1.0
MAX_RESTART_BACKOFF_S = 30.0
WATCH_PERIOD_S = 0.2
#: A gateway that ran this long before it exited restarts after the shortest back-off, s.
STABLE_S = 10.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m backend.gateway",
                                     description="The tele-operation gateway (text and binary protocols).")
    parser.add_argument("--backend-link", type=Path, required=True, metavar="SOCKET",
                        help="the backend's gateway link (a Unix-domain socket)")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback)")
    parser.add_argument("--gateway-port", type=int, default=6347, help="text protocol port (0: any free one)")
    parser.add_argument("--openfresco-port", type=int, default=8090, help="binary protocol port (0: any free)")
    parser.add_argument("--openfresco-map", type=Path, default=None, help="JSON mapping of the binary protocol")
    parser.add_argument("--allow", action="append", default=None, metavar="CIDR",
                        help="client networks allowed to connect (repeatable; default loopback only)")
    parser.add_argument("--max-message-bytes", type=int, default=4096)
    parser.add_argument("--idle-timeout-s", type=float, default=300.0)
    parser.add_argument("--open-timeout-s", type=float, default=15.0,
                        help="seconds a connection may take to open its session before it is closed")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the gateway until SIGTERM; 2 on a bad command line or no token."""
    from backend.gateway.access import LOOPBACK, AccessPolicy

    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s gateway %(levelname)s %(message)s")
    token = os.environ.get(TOKEN_VARIABLE)
    if not token:
        print(f"python -m backend.gateway: {TOKEN_VARIABLE} is not set", file=sys.stderr)
        return 2
    try:
        policy = AccessPolicy(allowed_clients=tuple(args.allow or LOOPBACK),
                              api_key=os.environ.get(API_KEY_VARIABLE) or None,
                              max_message_bytes=args.max_message_bytes, idle_timeout_s=args.idle_timeout_s,
                              open_timeout_s=args.open_timeout_s)
    except ValueError as exc:
        print(f"python -m backend.gateway: {exc}", file=sys.stderr)
        return 2
    # Before any thread starts: they all inherit it (the servers' and the link's).
    log.info("scheduling: %s", scheduling.raise_priority(scheduling.GATEWAY_FIFO_PRIORITY, scheduling.NICE_RAISE))
    asyncio.run(_serve(args, token, policy))
    return 0


async def _serve(args, token: str, policy) -> None:
    from backend.gateway.access import SingleController
    from backend.gateway.binary_server import BinaryServer
    from backend.gateway.mapping import default_mapping, load_mapping
    from backend.gateway.remote_box import BackendRemoteBox, RemoteRefused
    from backend.gateway.text_server import TextServer

    backend = BackendRemoteBox(args.backend_link, token)
    box = SingleController(backend)
    mapping = load_mapping(args.openfresco_map) if args.openfresco_map else default_mapping()
    boxes = tuple(await asyncio.to_thread(backend.boxes))       # the station's: a control point each
    text = TextServer(box, policy, host=args.host, port=args.gateway_port, boxes=boxes)
    binary = BinaryServer(box, mapping, host=args.host, port=args.openfresco_port, policy=policy, boxes=boxes)
    # A gateway that died left its session holding control in the backend: this start ends it.
    try:
        await asyncio.to_thread(backend.hold, "gateway restarted")
        await asyncio.to_thread(backend.close)
    except RemoteRefused as exc:
        log.info("no session to release in the backend (%s)", exc.reason)
    text_port = await asyncio.to_thread(text.start)
    binary_port = await asyncio.to_thread(binary.start)
    print(f"gateway listening: text on {args.host}:{text_port}, binary on {args.host}:{binary_port}", flush=True)
    stopping = asyncio.Event()
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGTERM, stopping.set)
    loop.add_signal_handler(signal.SIGINT, stopping.set)
    parent = os.getppid()
    try:
        while not stopping.is_set():
            if os.getppid() != parent:          # the backend is gone (a kill -9): so is its gateway
                log.warning("the backend (pid %d) is gone; stopping", parent)
                break
            try:
                await asyncio.to_thread(backend.report_sessions, text.sessions() + binary.sessions())
            except RemoteRefused as exc:
                log.warning("could not report the sessions to the backend: %s", exc.reason)
            try:
                await asyncio.wait_for(stopping.wait(), REPORT_PERIOD_S)
            except asyncio.TimeoutError:
                pass
    finally:
        await asyncio.to_thread(text.stop)
        await asyncio.to_thread(binary.stop)


class GatewaySupervisor:
    """Starts, watches and restarts the gateway process from the backend.

    Parameters
    ----------
    command : list of str
        The process's command line (``command_for`` builds it).
    token : str
        The per-start gateway token, passed in the environment.
    log_path : Path
        Where the process's output goes.
    """

    def __init__(self, command: list[str], token: str, log_path: Path):
        self.command, self.token, self.log_path = command, token, log_path
        self.process: subprocess.Popen | None = None
        self.restarts = 0
        self.last_error: str | None = None
        self._stopping = threading.Event()
        self._thread: threading.Thread | None = None
        self._spawned_at = 0.0

    @staticmethod
    def command_for(backend_link: Path, host: str, gateway_port: int, openfresco_port: int,
                    openfresco_map: Path | None = None, allow: list[str] | None = None) -> list[str]:
        """The gateway's command line: the backend's gateway link (its socket), where to
        listen, the binary protocol's mapping file and the client networks allowed
        (default loopback)."""
        command = [sys.executable, "-m", "backend.gateway", "--backend-link", str(backend_link), "--host", host,
                   "--gateway-port", str(gateway_port), "--openfresco-port", str(openfresco_port)]
        if openfresco_map is not None:
            command += ["--openfresco-map", str(openfresco_map)]
        for network in allow or ():
            command += ["--allow", network]
        return command

    def start(self) -> None:
        self._spawn()
        self._thread = threading.Thread(target=self._watch, daemon=True, name="gateway-supervisor")
        self._thread.start()

    @property
    def pid(self) -> int | None:
        return None if self.process is None else self.process.pid

    @property
    def state(self) -> str:
        if self.process is None:
            return "not-started"
        return "running" if self.process.poll() is None else f"exited ({self.process.returncode})"

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after 10 s; not restarted."""
        self._stopping.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.process is not None:
            terminate(self.process)

    def _spawn(self) -> None:
        env = dict(os.environ, **{TOKEN_VARIABLE: self.token})
        with open(self.log_path, "ab") as log_file:
            self.process = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=log_file,
                                            stderr=subprocess.STDOUT, env=env)
        self._spawned_at = time.monotonic()
        log.info("gateway started, pid %d", self.process.pid)

    def _watch(self) -> None:
        backoff_s = RESTART_BACKOFF_S
        while not self._stopping.is_set():
            process = self.process
            if process is not None and process.poll() is not None:
                log.error("the gateway exited with status %s; restarting in %.0f s", process.returncode, backoff_s)
                self.last_error = f"exited with status {process.returncode}"
                lived_s = time.monotonic() - self._spawned_at
                if self._stopping.wait(backoff_s):
                    return
                # One that keeps dying at once (a port in use) is retried less and less often.
                backoff_s = min(MAX_RESTART_BACKOFF_S, 2 * backoff_s) if lived_s < STABLE_S else RESTART_BACKOFF_S
                try:
                    self._spawn()
                    self.restarts += 1
                except OSError as exc:
                    self.last_error = f"{type(exc).__name__}: {exc}"[:500]
                    log.exception("could not restart the gateway")
                continue
            self._stopping.wait(WATCH_PERIOD_S)
