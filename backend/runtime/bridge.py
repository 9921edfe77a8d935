"""The backend's link to the control worker: heartbeats, commands, and steps.

A thread keeps a :class:`WorkerClient` connected (the supervisor restarts a
dead worker; the bridge reconnects), sends a heartbeat every period (the
worker holds the box if they stop), and takes every pushed ``step`` event to
``store`` — the database — and acknowledges it only once it is stored, so a
backend killed mid-run loses nothing: the worker redelivers unacknowledged
steps on the next connection. Other events go to ``on_event``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from control_worker.worker.client import WorkerClient, WorkerError

log = logging.getLogger(__name__)


class WorkerUnavailable(RuntimeError):
    code = "worker-unavailable"


class WorkerBridge:
    """Parameters
    ----------
    socket_path : str
    store : callable(entry) -> None
        Stores a journal entry ``{"seq", "record", ...}``; raising leaves it
        unacknowledged (it comes again).
    on_event : callable(name, data) -> None, optional
    heartbeat_period_s : float
    """

    def __init__(self, socket_path: str, store: Callable[[dict], None],
                 on_event: Callable[[str, dict], None] | None = None, heartbeat_period_s: float = 0.5):
        self.socket_path = socket_path
        self.store = store
        self.on_event = on_event
        self.heartbeat_period_s = heartbeat_period_s
        self.client: WorkerClient | None = None
        self.stored = 0
        self._stopping = threading.Event()
        self._threads = [threading.Thread(target=self._connection_loop, daemon=True, name="bridge-conn")]

    @property
    def connected(self) -> bool:
        return self.client is not None and self.client.connected

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        self._stopping.set()
        if self.client is not None:
            self.client.close()
        for thread in self._threads:
            thread.join(timeout=5)

    def call(self, method: str, params: dict | None = None, timeout_s: float = 10.0):
        client = self.client
        if client is None or not client.connected:
            raise WorkerUnavailable("the control worker is not connected")
        return client.request(method, params or {}, timeout_s)

    # ---- the connection thread ---------------------------------------------------------
    def _connection_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                client = WorkerClient(self.socket_path, connect_timeout_s=1.0)
            except OSError:
                self._stopping.wait(0.2)
                continue
            self.client = client
            log.info("connected to the control worker")
            try:
                self._serve(client)
            finally:
                client.close()
                self.client = None
                log.warning("control worker connection lost")

    def _serve(self, client: WorkerClient) -> None:
        next_beat = 0.0
        while client.connected and not self._stopping.is_set():
            now = time.monotonic()
            if now >= next_beat:
                try:
                    client.call("heartbeat", timeout_s=2.0)
                except (WorkerError, TimeoutError, OSError):
                    return
                next_beat = now + self.heartbeat_period_s
            try:
                message = client.events.get(timeout=min(0.1, self.heartbeat_period_s))
            except queue.Empty:
                continue
            self._dispatch(client, message["event"], message.get("data", {}))

    def _dispatch(self, client: WorkerClient, event: str, data: dict) -> None:
        if event == "step":
            try:
                self.store(data)
            except Exception:  # noqa: BLE001 - see below
                # Acknowledgements cover every seq up to the one given, so after a
                # failure nothing later may be acknowledged: reconnect, and the
                # worker redelivers from the first unacknowledged step.
                log.exception("could not store step %s; reconnecting for redelivery", data.get("seq"))
                client.close()
                return
            self.stored += 1
            try:
                client.call("ack", up_to=int(data["seq"]), timeout_s=5.0)
            except (WorkerError, TimeoutError, OSError) as exc:
                log.warning("ack of step %s failed (%s); it will be redelivered", data.get("seq"), exc)
        if self.on_event is not None:
            self.on_event(event, data)
