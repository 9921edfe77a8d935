"""Telemetry from the worker's shared memory to websocket subscribers.

One asyncio task reads the snapshot at the highest subscribed rate and puts a
message of each subscriber's chosen signals in that subscriber's bounded queue
when it is due. A full queue is coalesced (the oldest message is dropped for
the newest); a subscriber that stays full for ``DROP_AFTER`` consecutive
messages is disconnected. Nothing a client does can slow the reader, other
clients or the worker. History for seeding a chart comes from the sample ring.
"""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from control_worker.worker.shared_state import SIGNALS, SharedStateError, SharedStateReader

log = logging.getLogger(__name__)

QUEUE_SIZE = 8
DROP_AFTER = 200            # consecutive coalesced messages before a client is dropped
MAX_RATE_HZ = 100.0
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


def validate_subscription(signals, rate_hz) -> tuple[tuple[str, ...], float]:
    names = tuple(signals or DEFAULT_SIGNALS)
    unknown = sorted(set(names) - SIGNAL_NAMES)
    if unknown:
        raise ValueError(f"unknown signals {unknown}; available: {sorted(SIGNAL_NAMES)}")
    rate = float(rate_hz)
    if not 0 < rate <= MAX_RATE_HZ:
        raise ValueError(f"rate must be in (0, {MAX_RATE_HZ:g}] Hz")
    return names, rate


def _jsonable(value):
    if isinstance(value, np.ndarray):
        value = value[0] if value.ndim >= 1 and value.shape[0] == 1 else value   # one box: unwrap
        return value.tolist()
    return value


class TelemetryHub:
    def __init__(self, shm_name: str):
        self.shm_name = shm_name
        self.subscribers: set[Subscription] = set()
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

    def history(self, signals: tuple[str, ...], seconds: float, max_points: int = 2000) -> dict:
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
        """Read the snapshot and feed the subscribers, forever."""
        while True:
            rate = max((s.rate_hz for s in self.subscribers), default=5.0)
            await asyncio.sleep(1.0 / rate)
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
