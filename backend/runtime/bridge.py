"""The backend's link to the control worker: heartbeats, commands, and steps.

A thread keeps a :class:`WorkerClient` connected (the supervisor restarts a
dead worker; the bridge reconnects) and takes every pushed ``step`` event to
``store`` — the database — and acknowledges it only once it is stored, so a
backend killed mid-run loses nothing: the worker redelivers unacknowledged
steps on the next connection. Steps are stored in sequence order and the
acknowledgement (cumulative: it covers every seq up to the one given) names
only the highest seq up to which every step is stored: after a reconnect a
live step n can arrive before a redelivered n − 1, and is held back until the
gap fills (or, past ``MAX_HELD_STEPS``, the connection is re-established).

A second thread per connection sends a heartbeat every period (the worker
holds the box if they stop). It is not the storing thread: a store that waits
(a database write-locked by another connection waits up to
``backend.db.session.BUSY_TIMEOUT_S``, a slow disk) would otherwise starve the
worker's watchdog and hold the box mid-sequence while the backend is alive;
the steps meanwhile stay durable in the worker's journal.

:meth:`WorkerBridge.call` refuses parameters above ``MAX_PARAMS_BYTES`` or
with non-finite numbers before they reach the worker, and reports a broken
link (a closed socket, a broken pipe) as :class:`WorkerUnavailable`.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable

from control_worker.worker.client import WorkerClient, WorkerError

log = logging.getLogger(__name__)

MAX_PARAMS_BYTES = 64 * 1024      # a command's parameters as JSON; the worker reads lines of bounded length
PLAN_EVENTS = frozenset({"plan-done", "abort"})   # handed to ``notify``
WORKER_RESTARTED = "worker-restarted"            # told to ``notify`` when a new worker answers
MAX_HELD_STEPS = 10_000           # out-of-order steps held back for a gap; beyond, reconnect for redelivery


class WorkerUnavailable(RuntimeError):
    code = "worker-unavailable"


class StepSequence:
    """Which journal steps to store next, and up to which seq to acknowledge.

    Parameters
    ----------
    acked_seq : int
        The worker's acknowledged seq when the connection opened: every step up
        to it is stored already.
    """

    def __init__(self, acked_seq: int):
        self.stored_up_to = acked_seq
        self._held: dict[int, dict] = {}

    @property
    def held(self) -> int:
        """Steps received ahead of a gap, waiting for it to fill."""
        return len(self._held)

    def receive(self, entry: dict) -> list[dict]:
        """The entries now ready to store, in seq order (none while a gap is open).

        An entry at or below :attr:`stored_up_to` is a redelivery of a stored
        step and is dropped.
        """
        seq = int(entry["seq"])
        if seq > self.stored_up_to:
            self._held[seq] = entry
        ready, following = [], self.stored_up_to + 1
        while following in self._held:
            ready.append(self._held.pop(following))
            following += 1
        return ready

    def stored(self, entry: dict) -> None:
        """``entry`` (the next in order) is stored."""
        self.stored_up_to = int(entry["seq"])


class WorkerBridge:
    """Parameters
    ----------
    socket_path : str
    store : callable(entry) -> None
        Stores a journal entry ``{"seq", "record", ...}``; raising leaves it
        unacknowledged (it comes again).
    heartbeat_period_s : float
    notify : callable(event, data) -> None, optional
        Told of the worker's ``plan-done`` and ``abort`` events (the end of a plan),
        on the storing thread, so after the steps that came before them.
    """

    def __init__(self, socket_path: str, store: Callable[[dict], None], heartbeat_period_s: float = 0.5,
                 notify: Callable[[str, dict], None] | None = None):
        self.socket_path = socket_path
        self.store = store
        self.notify = notify
        self.heartbeat_period_s = heartbeat_period_s
        self.client: WorkerClient | None = None
        self.stored = 0
        self._stopping = threading.Event()
        self._worker_pid: int | None = None       # the last worker connected, to tell a new one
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

    def call(self, method: str, params: dict | None = None, timeout_s: float = 10.0,
             while_waiting: Callable[[], None] | None = None):
        """Send ``method`` to the worker and wait (at most ``timeout_s`` s) for its result;
        ``while_waiting`` is called once it is sent (:meth:`WorkerClient.request`).

        Raises
        ------
        WorkerUnavailable
            Not connected, or the link broke while sending or waiting.
        WorkerError
            The worker refused; ``invalid-params`` too for parameters larger
            than ``MAX_PARAMS_BYTES`` as JSON or holding NaN or infinities,
            which are never sent.
        TimeoutError
            No answer in time.
        """
        params = params or {}
        try:
            size = len(json.dumps(params, allow_nan=False))
        except (ValueError, TypeError) as exc:
            raise WorkerError("invalid-params", f"parameters must be finite JSON values ({exc})") from None
        if size > MAX_PARAMS_BYTES:
            raise WorkerError("invalid-params", f"parameters of {size} bytes; at most {MAX_PARAMS_BYTES}")
        client = self.client
        if client is None or not client.connected:
            raise WorkerUnavailable("the control worker is not connected")
        try:
            return client.request(method, params, timeout_s, while_waiting)
        except OSError as exc:
            raise WorkerUnavailable(f"the link to the control worker broke ({exc})") from None
        except WorkerError as exc:
            if exc.code == "disconnected":
                raise WorkerUnavailable("the control worker went away before it answered") from None
            raise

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
        try:
            status = client.call("status", timeout_s=5.0)
            sequence = StepSequence(int(status["journal"]["acked_seq"]))
        except (WorkerError, TimeoutError, OSError, KeyError, TypeError, ValueError) as exc:
            log.warning("could not read the worker's acknowledged step (%s); reconnecting", exc)
            return
        self._new_worker(status.get("pid"))
        beats = threading.Thread(target=self._beat, args=(client,), daemon=True, name="bridge-heartbeat")
        beats.start()
        try:
            while client.connected and not self._stopping.is_set():
                try:
                    message = client.events.get(timeout=0.1)
                except queue.Empty:
                    continue
                self._dispatch(client, sequence, message["event"], message.get("data", {}))
        finally:
            client.close()
            beats.join(timeout=5)

    def _new_worker(self, pid) -> None:
        """A worker other than the last one answers: what the last was running ended with it
        (``notify(WORKER_RESTARTED, {previous_pid, pid})``; a reconnection to the same worker is none)."""
        previous, self._worker_pid = self._worker_pid, pid
        if previous is None or pid == previous or self.notify is None:
            return
        try:
            self.notify(WORKER_RESTARTED, {"previous_pid": previous, "pid": pid})
        except Exception:  # noqa: BLE001 - the archive's bookkeeping never stops the connection
            log.exception("telling the archive of the worker's restart failed")

    def _beat(self, client: WorkerClient) -> None:
        """A heartbeat every period while ``client`` is connected; a heartbeat that
        fails closes the connection (the connection thread then reconnects)."""
        while client.connected and not self._stopping.is_set():
            try:
                client.call("heartbeat", timeout_s=2.0)
            except (WorkerError, TimeoutError, OSError):
                client.close()
                return
            self._stopping.wait(self.heartbeat_period_s)

    def _dispatch(self, client: WorkerClient, sequence: StepSequence, event: str, data: dict) -> None:
        if event == "step":
            self._store_in_order(client, sequence, data)
        elif event in PLAN_EVENTS and self.notify is not None:
            try:
                self.notify(event, data)
            except Exception:  # noqa: BLE001 - a record of the plan's end lost; the link stays
                log.exception("could not record the worker's %s event", event)

    def _store_in_order(self, client: WorkerClient, sequence: StepSequence, data: dict) -> None:
        acked = sequence.stored_up_to
        for entry in sequence.receive(data):
            try:
                self.store(entry)
            except Exception:  # noqa: BLE001 - see below
                # Acknowledgements cover every seq up to the one given, so after a
                # failure nothing later may be acknowledged: reconnect, and the
                # worker redelivers from the first unacknowledged step.
                log.exception("could not store step %s; reconnecting for redelivery", entry.get("seq"))
                client.close()
                return
            sequence.stored(entry)
            self.stored += 1
        if sequence.held > MAX_HELD_STEPS:
            log.warning("%d steps held behind a gap after seq %d; reconnecting for redelivery",
                        sequence.held, sequence.stored_up_to)
            client.close()
        if sequence.stored_up_to > acked:
            try:
                client.call("ack", up_to=sequence.stored_up_to, timeout_s=5.0)
            except (WorkerError, TimeoutError, OSError) as exc:
                log.warning("ack of step %s failed (%s); it will be redelivered", sequence.stored_up_to, exc)
