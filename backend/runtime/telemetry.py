"""Telemetry from the worker's shared memory to websocket subscribers.

One asyncio task reads the snapshot at the hub's own fixed rate
(``read_rate_hz``, whatever any client asks) and puts a message of each
subscriber's chosen signals in that subscriber's bounded queue when it is due.
A full queue is coalesced (the oldest message is dropped for the newest); a
subscriber that stays full for ``DROP_AFTER`` consecutive messages is
disconnected. Every request parameter is bounded (:func:`parse_subscription`),
so nothing a client does can slow the reader, other clients or the worker.
History for seeding a chart comes from the sample ring. It is read,
decimated and serialised in a separate process (:func:`history_json`): a 10 s
history is ~0.3 MB of JSON, and ``json.dumps`` holds the GIL for the whole
call, so on a thread it would stall the event loop, e-stops included. At most
``HISTORY_CONCURRENCY`` are computed at once and ``HISTORY_WAITING`` wait, and
requests for the same signals and length within ``HISTORY_REUSE_S`` share one
(200 viewers opening the same page cost one history, not 200). Each sample
message is serialised once per signal set, however many subscribers take it, and
says how many are watching (``watchers``: login sessions with a telemetry socket
open, a socket without one counting alone; the dashboard's "watching" count, so a
viewer whose shell and monitoring page each subscribe counts once).

Fair shares (:func:`fair_shares`): all subscribers together get at most
``MAX_MESSAGES_PER_S`` messages a second, so viewers can never saturate the
event loop that also carries e-stops and commands. That budget is shared per
login session, not per socket, max-min fair (each session gets what it asks
or the equal share of what is left, whichever is less), so one session's
sockets never lower another session's rate. A session asks at most
``SESSION_MAX_RATE_HZ`` across its sockets, whatever they ask. Operators'
sessions (role operator or admin, :data:`PRIORITY_ROLES`) are served first,
out of at most ``OPERATOR_SHARE`` of the budget; viewers share what is left.
A session's allotment is split among its own sockets the same max-min way.
The viewers' part also follows the event loop's load (:meth:`TelemetryHub.pace`):
when the reader wakes late on average, the loop is behind and the viewers'
part is cut (down to ``MIN_VIEWER_PART``), and given back step by step once
reads are on time, so a loaded machine slows viewers, not operators. The
shares are recomputed only when a subscription comes or goes or that part
changes, and each read offers operators' messages first.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import multiprocessing
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from control_worker.worker.shared_state import SIGNALS, SharedStateError, SharedStateReader

log = logging.getLogger(__name__)

QUEUE_SIZE = 8
DROP_AFTER = 200            # consecutive coalesced messages before a client is dropped
MIN_RATE_HZ = 0.1
MAX_RATE_HZ = 100.0
MAX_HISTORY_S = 60.0
HISTORY_MAX_POINTS = 500   # per history, whatever its length: a chart's seed, not the archive
HISTORY_CONCURRENCY = 1     # histories computed at once (each reads up to 60 s of the ring)
HISTORY_WAITING = 64        # histories allowed to wait for a slot; more are refused
HISTORY_REUSE_S = 0.25      # a history is handed to identical requests for this long (s)
# Sample messages per second to all subscribers together, shared by fair_shares: past
# it viewers would saturate the event loop that also carries e-stops and commands (200
# viewers at 20 Hz asked for 4000 a second, and the loop had no time left for anything else).
MAX_MESSAGES_PER_S = 1000.0
# What one login session may ask across its sockets (Hz): two dashboard tabs at the
# monitoring page's fastest rate ask 2 x (20 + 50) Hz; more sockets only split it.
SESSION_MAX_RATE_HZ = 150.0
# Roles whose sessions are served before viewers', and the part of the budget they may
# take first (the rest is the viewers' at least, so operators cannot take the loop either).
PRIORITY_ROLES = frozenset({"operator", "admin"})
OPERATOR_SHARE = 0.5
# The viewers' part of their budget follows what the event loop carries. Reads that wake
# later than LATE_READ_S on average over PACE_WINDOW_S mean the loop is behind (with the
# viewers' sends, or anything else): their part is cut by PACE_CUT. Reads on time give
# PACE_STEP of it back per window, up to the whole. Operators' part is never cut, and
# viewers keep at least MIN_VIEWER_PART.
PACE_WINDOW_S = 0.5
LATE_READ_S = 0.01
PACE_CUT = 0.7
PACE_STEP = 0.05
MIN_VIEWER_PART = 0.1
SIGNAL_NAMES = frozenset(s.name for s in SIGNALS)
DEFAULT_SIGNALS = ("time", "wall_time", "phase", "stroke", "force", "measured_displacement",
                   "measured_load", "pressure_state")


DROPPED = None              # the last message a dropped subscriber's queue holds


@dataclass(eq=False)
class Subscription:
    signals: tuple[str, ...]
    rate_hz: float
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(QUEUE_SIZE))
    last_due: float = -math.inf     # when its last message was due (the hub's clock, s)
    coalesced: int = 0
    consecutive_full: int = 0
    dropped: bool = False
    session: str | None = None      # whose it is (a login session's key); None: this socket alone
    role: str = "viewer"            # the session's role: PRIORITY_ROLES are served first

    @property
    def share_key(self):
        """What the budget is shared by: the session, or this subscription alone."""
        return self if self.session is None else self.session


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


def _max_min(asked: dict, capacity: float) -> dict:
    """``capacity`` shared max-min fair among ``asked`` ({key: rate}): in ascending order of
    what they ask, each gets that or an equal part of what is left, whichever is less."""
    allotted, left = {}, capacity
    ordered = sorted(asked.items(), key=lambda item: item[1])
    for n, (key, rate) in enumerate(ordered):
        allotted[key] = min(rate, left / (len(ordered) - n))
        left -= allotted[key]
    return allotted


def fair_shares(subscriptions, budget: float = MAX_MESSAGES_PER_S,
                viewer_part: float = 1.0) -> dict[Subscription, float]:
    """Each subscription's rate (Hz) out of ``budget`` messages a second, operators' first.

    Sessions (:attr:`Subscription.share_key`) ask the sum of their sockets' rates, at
    most ``SESSION_MAX_RATE_HZ``. Operators' sessions (a role in :data:`PRIORITY_ROLES`)
    share up to ``OPERATOR_SHARE`` of ``budget`` max-min fair; the viewers' sessions share
    ``viewer_part`` of the rest the same way; each session's allotment is then shared among
    its sockets. So a rate is never lowered by another session's sockets, only by more
    sessions (or, for viewers, by a loop that cannot carry their messages).
    """
    sessions: dict = {}
    for subscription in subscriptions:
        sessions.setdefault(subscription.share_key, []).append(subscription)
    asked = {key: min(SESSION_MAX_RATE_HZ, sum(s.rate_hz for s in group)) for key, group in sessions.items()}
    first = {key for key, group in sessions.items() if any(s.role in PRIORITY_ROLES for s in group)}
    allotted = _max_min({key: asked[key] for key in first}, OPERATOR_SHARE * budget)
    allotted.update(_max_min({key: rate for key, rate in asked.items() if key not in first},
                             viewer_part * (budget - sum(allotted.values()))))
    shares: dict[Subscription, float] = {}
    for key in sorted(sessions, key=lambda k: k not in first):           # operators' first
        shares.update(_max_min({s: s.rate_hz for s in sessions[key]}, allotted[key]))
    return shares


def _jsonable(value):
    if isinstance(value, np.ndarray):
        value = value[0] if value.ndim >= 1 and value.shape[0] == 1 else value   # one box: unwrap
        return value.tolist()
    return value


def history_message(reader: SharedStateReader | None, signals: tuple[str, ...], seconds: float,
                    period_s: float, max_points: int = HISTORY_MAX_POINTS) -> dict:
    """The last ``seconds`` of the ring signals among ``signals``, decimated by stride
    to at most ``max_points`` points (``period_s``: the worker's tick, s)."""
    ring = set(reader.ring_signals()) if reader is not None else set()
    chosen = [s for s in signals if s in ring]
    if reader is None or not chosen:
        return {"type": "history", "signals": chosen, "values": {s: [] for s in chosen}}
    rows = reader.last(int(seconds / period_s)).rows
    stride = max(1, math.ceil(len(rows) / max_points))
    columns = reader.unpack(rows[::-1][::stride][::-1])          # the newest row always included
    return {"type": "history", "signals": chosen, "values": {s: _jsonable_rows(columns[s]) for s in chosen}}


_process_reader: SharedStateReader | None = None


def history_json(shm_name: str, signals: tuple[str, ...], seconds: float, period_s: float) -> str:
    """:func:`history_message` as JSON text, in the history process (its own reader, kept)."""
    global _process_reader
    if _process_reader is not None and not _process_reader.writer_alive(timeout_s=1.0):
        _process_reader.close()
        _process_reader = None
    if _process_reader is None:
        try:
            _process_reader = SharedStateReader.attach(shm_name)
        except (FileNotFoundError, SharedStateError):
            _process_reader = None
    return json.dumps(history_message(_process_reader, signals, seconds, period_s))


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
    clock : callable
        Monotonic seconds, which the subscribers' periods are counted on.
    """

    def __init__(self, shm_name: str, read_rate_hz: float = MAX_RATE_HZ,
                 clock: Callable[[], float] = time.monotonic):
        self.shm_name = shm_name
        rate = _bounded_number(read_rate_hz, "read_rate_hz", MIN_RATE_HZ, MAX_RATE_HZ, "Hz")
        self.read_period_s = 1.0 / rate
        self.clock = clock
        self.subscribers: set[Subscription] = set()
        self._plan: tuple[dict[Subscription, float], int] | None = None    # shares, watchers
        self.viewer_part = 1.0              # of the viewers' budget, as the loop's load allows (pace)
        self._pace_started, self._pace_late_s, self._pace_reads = 0.0, 0.0, 0    # this window's reads
        self._history_slots = asyncio.Semaphore(HISTORY_CONCURRENCY)
        self._history_pending = 0
        self._recent_histories: dict[tuple, tuple[float, asyncio.Future]] = {}
        self.history_executor: Executor | None = None     # the history process, started on first use
        self.history_job = history_json
        self._reader: SharedStateReader | None = None
        self._attaching = threading.Lock()      # one re-attach at a time (reader() is asked from threads)
        self._writer_pid = 0
        self.latest: dict | None = None

    # ---- the shared memory ------------------------------------------------------------
    def reader(self) -> SharedStateReader | None:
        """The attached reader; re-attaches when the worker restarted (new segment).

        Asked by the reading task and by other threads (a hybrid run's steps on the
        backend's box): the reader is looked at once, and one re-attach happens at a
        time. A re-attach closes the old reader, so a thread still holding it gets
        ``ReaderClosedError`` (a ``SharedStateError``) from its next read and asks again."""
        reader = self._reader
        if reader is not None and reader.writer_alive(timeout_s=1.0):
            return reader
        with self._attaching:
            if self._reader is not reader:
                return self._reader             # another thread re-attached meanwhile
            if reader is not None:
                reader.close()
                self._reader = None
            try:
                self._reader = SharedStateReader.attach(self.shm_name)
            except (FileNotFoundError, SharedStateError, ValueError):     # ValueError: a segment being
                return None                                                  # created, not sized yet
            return self._reader

    def _period_s(self) -> float:
        return float(self.latest["period_s"]) if self.latest and self.latest["period_s"] > 0 else 1e-3

    async def history_text(self, signals: tuple[str, ...], seconds: float) -> str:
        """:func:`history_message` as JSON text, computed and serialised in the history process.

        An identical request being computed, or computed less than
        ``HISTORY_REUSE_S`` ago, shares that result. Otherwise at most
        ``HISTORY_CONCURRENCY`` run at once and ``HISTORY_WAITING`` wait;
        beyond that :class:`HistoryBusy` is raised at once.
        """
        key, now = (signals, seconds), time.monotonic()
        self._recent_histories = {k: (t, f) for k, (t, f) in self._recent_histories.items()
                                  if not f.done() or (now - t <= HISTORY_REUSE_S and f.exception() is None)}
        if key not in self._recent_histories:
            if self._history_pending >= HISTORY_CONCURRENCY + HISTORY_WAITING:
                raise HistoryBusy("too many charts loading at once; try again")
            self._recent_histories[key] = (now, asyncio.ensure_future(self._compute_history(signals, seconds)))
        return await asyncio.shield(self._recent_histories[key][1])

    async def _compute_history(self, signals: tuple[str, ...], seconds: float) -> str:
        self._history_pending += 1
        try:
            async with self._history_slots:
                if self.history_executor is None:
                    self.history_executor = ProcessPoolExecutor(
                        HISTORY_CONCURRENCY, mp_context=multiprocessing.get_context("spawn"))
                return await asyncio.get_running_loop().run_in_executor(
                    self.history_executor, self.history_job, self.shm_name, signals, seconds, self._period_s())
        finally:
            self._history_pending -= 1

    # ---- subscribers -------------------------------------------------------------------
    def subscribe(self, signals=None, rate_hz: float = 20.0, session: str | None = None,
                  role: str = "viewer") -> Subscription:
        """A subscription to ``signals`` asking ``rate_hz``; ``session`` (a login session's key)
        and its ``role`` decide its share (:func:`fair_shares`), and one session's sockets
        count once in ``watchers``."""
        names, rate = validate_subscription(signals, rate_hz)
        subscription = Subscription(names, rate, session=session, role=role)
        self.subscribers.add(subscription)
        self._plan = None
        return subscription

    def unsubscribe(self, subscription: Subscription) -> None:
        self.subscribers.discard(subscription)
        self._plan = None

    def _planned(self) -> tuple[dict[Subscription, float], int]:
        """The shares and the watcher count, computed again only after a subscription came or went."""
        if self._plan is None:
            self._plan = (fair_shares(self.subscribers, viewer_part=self.viewer_part),
                          len({s.share_key for s in self.subscribers}))
        return self._plan

    def _offer(self, subscription: Subscription, message: str) -> None:
        q = subscription.queue
        if q.full():
            q.get_nowait()                      # coalesce: the newest replaces the oldest
            subscription.coalesced += 1
            subscription.consecutive_full += 1
            if subscription.consecutive_full >= DROP_AFTER:
                subscription.dropped = True
                self.unsubscribe(subscription)
                while not q.empty():
                    q.get_nowait()
                q.put_nowait(DROPPED)          # the handler closes the socket at its next message
                return
        else:
            subscription.consecutive_full = 0
        q.put_nowait(message)

    async def run(self) -> None:
        """Read the snapshot every ``read_period_s`` and feed the subscribers, forever."""
        while True:
            asleep_until = self.clock() + self.read_period_s
            await asyncio.sleep(self.read_period_s)
            now = self.clock()
            self.pace(now - asleep_until, now)          # how long the loop kept the reader waiting
            reader = self.reader()
            if reader is None:
                continue
            try:
                snapshot = reader.snapshot()
            except SharedStateError:        # a stalled writer, or a reader another thread re-attached
                continue
            self.publish(snapshot, now)

    def pace(self, lateness_s: float, now: float) -> None:
        """Note that a read woke ``lateness_s`` late; once per ``PACE_WINDOW_S``, cut the
        viewers' part of the budget if the reads were late on average, else give some back."""
        if self._pace_reads == 0:
            self._pace_started = now
        self._pace_late_s += lateness_s
        self._pace_reads += 1
        if now - self._pace_started < PACE_WINDOW_S:
            return
        late = self._pace_late_s / self._pace_reads > LATE_READ_S
        self._pace_late_s, self._pace_reads = 0.0, 0
        part = max(MIN_VIEWER_PART, self.viewer_part * PACE_CUT) if late else min(1.0, self.viewer_part + PACE_STEP)
        if part != self.viewer_part:
            self.viewer_part = part
            self._plan = None

    def publish(self, snapshot: dict, now: float) -> None:
        """One read: ``snapshot`` to each subscriber due at ``now`` (the hub's clock, s),
        at its share's period, operators' first."""
        self.latest = snapshot
        shares, watchers = self._planned()
        texts: dict[tuple[str, ...], str] = {}
        for subscription, rate_hz in shares.items():
            # The period is the share's now: a share that grows takes effect at once, not
            # after a period set when it was small. A new subscriber starts now; reads that
            # came late are caught up on, by at most one message more.
            period_s = 1.0 / rate_hz
            due = subscription.last_due + period_s
            if now < due:
                continue
            subscription.last_due = max(due, now - 1.5 * period_s) if math.isfinite(due) else now
            if subscription.signals not in texts:          # once per signal set and read
                values = {name: _jsonable(snapshot[name]) for name in subscription.signals}
                texts[subscription.signals] = json.dumps({"type": "sample", "values": values,
                                                          "watchers": watchers})
            self._offer(subscription, texts[subscription.signals])

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        if self.history_executor is not None:
            self.history_executor.shutdown(wait=True, cancel_futures=True)
            self.history_executor = None


def _jsonable_rows(column: np.ndarray) -> list:
    if column.ndim >= 2 and column.shape[1] == 1:
        column = column[:, 0]                  # one box
    return column.tolist()
