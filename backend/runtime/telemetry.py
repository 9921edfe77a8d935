"""Telemetry from the worker's shared memory to websocket subscribers.

One asyncio task reads the snapshot at the hub's own fixed rate
(``read_rate_hz``, whatever any client asks) and puts a message of each
subscriber's chosen signals in that subscriber's bounded queue when it is due.
A full queue is coalesced (the oldest message is dropped for the newest); a
subscriber that stays full for ``DROP_AFTER`` consecutive messages is
disconnected. Every request parameter is bounded (:func:`parse_subscription`),
so nothing a client does can slow the reader, other clients or the worker.
History for seeding a chart comes from the sample ring, computed and
serialised off the event loop, at most ``HISTORY_CONCURRENCY`` at a time.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from control_worker.worker.shared_state import SIGNALS, SharedStateError, SharedStateReader

log = logging.getLogger(__name__)

QUEUE_SIZE = 8
DROP_AFTER = 200            # consecutive coalesced messages before a client is dropped
MIN_RATE_HZ = 0.1
MAX_RATE_HZ = 100.0
MAX_HISTORY_S = 60.0
HISTORY_MAX_POINTS = 2000
HISTORY_CONCURRENCY = 2     # histories computed at once (each reads up to 60 s of the ring)
HISTORY_WAITING = 64        # histories allowed to wait for a slot; more are refused
SIGNAL_NAMES = frozenset(s.name for s in SIGNALS)
DEFAULT_SIGNALS = ("time", "wall_time", "phase", "stroke", "force", "measured_displacement",
                   "measured_load", "pressure_state")


@dataclass(eq=False)
class Subscription:
    signals: tuple[str, ...]
    rate_hz: float
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(QUEUE_SIZE))
    next_due: float = 0.0
    coalesced: int = 0
    consecutive_full: int = 0
    dropped: bool = False


@dataclass(frozen=True)
class SubscriptionRequest:
    """A client's validated request: signal names, rate (Hz) and history length (s)."""

    signals: tuple[str, ...]
    rate_hz: float
    history_s: float


def _bounded_number(value, name: str, low: float, high: float, unit: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number of {unit}, not {value!r}"[:200])
    number = float(value)
    if not (math.isfinite(number) and low <= number <= high):
        raise ValueError(f"{name} must be between {low:g} and {high:g} {unit}")
    return number


def validate_subscription(signals, rate_hz) -> tuple[tuple[str, ...], float]:
    """Signal names (default :data:`DEFAULT_SIGNALS`) and a rate in
    [``MIN_RATE_HZ``, ``MAX_RATE_HZ``] Hz; ``ValueError`` otherwise."""
    if signals is None or signals == []:
        names = DEFAULT_SIGNALS
    elif not isinstance(signals, (list, tuple)) or not all(isinstance(n, str) for n in signals):
        raise ValueError("signals must be a list of signal names")
    elif len(signals) > len(SIGNAL_NAMES):
        raise ValueError(f"at most {len(SIGNAL_NAMES)} signals")
    else:
        names = tuple(dict.fromkeys(signals))            # each once, in the order asked
    unknown = sorted(set(names) - SIGNAL_NAMES)
    if unknown:
        shown = [n[:40] for n in unknown[:5]]
        raise ValueError(f"unknown signals {shown}; available: {sorted(SIGNAL_NAMES)}")
    return names, _bounded_number(rate_hz, "rate_hz", MIN_RATE_HZ, MAX_RATE_HZ, "Hz")


def parse_subscription(request) -> SubscriptionRequest:
    """A client's first message ``{"signals", "rate_hz", "history_s"}``, bounded.

    Raises
    ------
    ValueError
        Not an object, unknown or too many signals, a rate outside
        [``MIN_RATE_HZ``, ``MAX_RATE_HZ``] Hz or a history outside
        [0, ``MAX_HISTORY_S``] s (NaN and infinities included).
    """
    if not isinstance(request, dict):
        raise ValueError("a subscription is an object {signals, rate_hz, history_s}")
    names, rate = validate_subscription(request.get("signals"), request.get("rate_hz", 20.0))
    history = _bounded_number(request.get("history_s", 10.0), "history_s", 0.0, MAX_HISTORY_S, "s")
    return SubscriptionRequest(names, rate, history)


def _jsonable(value):
    if isinstance(value, np.ndarray):
        value = value[0] if value.ndim >= 1 and value.shape[0] == 1 else value   # one box: unwrap
        return value.tolist()
    return value


class HistoryBusy(RuntimeError):
    """Too many histories already waiting: the client should try again later."""


class TelemetryHub:
    """Parameters
    ----------
    shm_name : str
        The worker's shared-memory segment.
    read_rate_hz : float
        How often the snapshot is read (Hz), fixed: subscribers only choose
        how many of those reads they receive.
    """

    def __init__(self, shm_name: str, read_rate_hz: float = MAX_RATE_HZ):
        self.shm_name = shm_name
        rate = _bounded_number(read_rate_hz, "read_rate_hz", MIN_RATE_HZ, MAX_RATE_HZ, "Hz")
        self.read_period_s = 1.0 / rate
        self.subscribers: set[Subscription] = set()
        self._history_slots = asyncio.Semaphore(HISTORY_CONCURRENCY)
        self._history_pending = 0
        self._reader: SharedStateReader | None = None
        self._writer_pid = 0
        self.latest: dict | None = None

    # ---- the shared memory ------------------------------------------------------------
    def reader(self) -> SharedStateReader | None:
        """The attached reader; re-attaches when the worker restarted (new segment)."""
        if self._reader is not None and self._reader.writer_alive(timeout_s=1.0):
            return self._reader
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        try:
            self._reader = SharedStateReader.attach(self.shm_name)
        except (FileNotFoundError, SharedStateError):
            return None
        return self._reader

    def history(self, signals: tuple[str, ...], seconds: float, max_points: int = HISTORY_MAX_POINTS) -> dict:
        """The last ``seconds`` of the ring signals among ``signals``, decimated by stride."""
        reader = self.reader()
        ring = set(reader.ring_signals()) if reader is not None else set()
        chosen = [s for s in signals if s in ring]
        if reader is None or not chosen:
            return {"type": "history", "signals": chosen, "values": {s: [] for s in chosen}}
        period = float(self.latest["period_s"]) if self.latest and self.latest["period_s"] > 0 else 1e-3
        rows = reader.last(int(seconds / period)).rows
        stride = max(1, len(rows) // max_points)
        columns = reader.unpack(rows[::stride])
        return {"type": "history", "signals": chosen,
                "values": {s: _jsonable_rows(columns[s]) for s in chosen}}

    async def history_text(self, signals: tuple[str, ...], seconds: float) -> str:
        """:meth:`history` as JSON text, computed and serialised on a worker thread.

        At most ``HISTORY_CONCURRENCY`` run at once and ``HISTORY_WAITING`` wait;
        beyond that :class:`HistoryBusy` is raised at once.
        """
        if self._history_pending >= HISTORY_CONCURRENCY + HISTORY_WAITING:
            raise HistoryBusy("too many charts loading at once; try again")
        self._history_pending += 1
        try:
            async with self._history_slots:
                return await asyncio.to_thread(lambda: json.dumps(self.history(signals, seconds)))
        finally:
            self._history_pending -= 1

    # ---- subscribers -------------------------------------------------------------------
    def subscribe(self, signals=None, rate_hz: float = 20.0) -> Subscription:
        names, rate = validate_subscription(signals, rate_hz)
        subscription = Subscription(names, rate)
        self.subscribers.add(subscription)
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        self.subscribers.discard(subscription)

    def _offer(self, subscription: Subscription, message: dict) -> None:
        q = subscription.queue
        if q.full():
            q.get_nowait()                      # coalesce: the newest replaces the oldest
            subscription.coalesced += 1
            subscription.consecutive_full += 1
            if subscription.consecutive_full >= DROP_AFTER:
                subscription.dropped = True
                self.unsubscribe(subscription)
        else:
            subscription.consecutive_full = 0
        q.put_nowait(message)

    async def run(self) -> None:
        """Read the snapshot every ``read_period_s`` and feed the subscribers, forever."""
        while True:
            await asyncio.sleep(self.read_period_s)
            reader = self.reader()
            if reader is None:
                continue
            try:
                snapshot = reader.snapshot()
            except SharedStateError:
                continue
            self.latest = snapshot
            now = time.monotonic()
            for subscription in list(self.subscribers):
                if now < subscription.next_due:
                    continue
                subscription.next_due = max(subscription.next_due + 1.0 / subscription.rate_hz,
                                            now - 0.5 / subscription.rate_hz)
                values = {name: _jsonable(snapshot[name]) for name in subscription.signals}
                self._offer(subscription, {"type": "sample", "values": values})

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None


def _jsonable_rows(column: np.ndarray) -> list:
    if column.ndim >= 2 and column.shape[1] == 1:
        column = column[:, 0]                  # one box
    return column.tolist()
