"""The station's shared block: its epoch and rate, the hold-all policy, the members, the hold word.

The backend creates it (``lbcb-om-<digest>-station``); every box's worker
attaches to it. Its clock is the station's: tick k is at ``epoch + k·period``
on ``time.perf_counter_ns`` (CLOCK_MONOTONIC, the same in every process), so a
worker whose loop clock is anchored at the epoch runs station tick k when its
plant and the other boxes do.

The hold word is how one box's e-stop, trip or fault holds the others within
two ticks, without the backend: the box that latched writes it at once, on the
thread that latched (the e-stop's reading thread, or the loop), and every
other box reads it at the top of its next tick. Each box raises in its own
slot (one process writes a slot, so raises never race across processes); a
raise increments the slot's counter and records the kind and the station tick
it was raised at. The word is the counters' sum with the latest raise.

The block is float64 values (integers stored exactly):

=======  =============================================================
index    field
=======  =============================================================
0        magic ``MAGIC``
1        layout version
2        creator pid (the backend that created or last adopted it)
3        epoch, whole seconds of ``perf_counter_ns`` (split in two: exact
         whatever the machine's uptime)
4        epoch, nanoseconds within that second
5        rate, Hz
6        hold-all flag (1: a raise by one box holds every box)
7        number of boxes
8-10     the boxes' id codes (``BOX_CODES``: A 1, B 2, C 3; 0 unused)
16+8·s   slot s (box A 0, B 1, C 2): member pid (0: none)
17+8·s   member heartbeat (ticks run)
18+8·s   raise sequence (odd while the box writes its raise)
19+8·s   raise counter
20+8·s   kind of the last raise (``KIND_CODES``)
21+8·s   station tick of the last raise
=======  =============================================================
"""

from __future__ import annotations

import _posixshmem
import os
import sys
import threading
import time
from multiprocessing import resource_tracker, shared_memory
from typing import NamedTuple

import numpy as np

from control_worker.hardware.plant_link import read_consistent
from control_worker.processes import pid_alive

MAGIC = 7.0e15 + 47.0
VERSION = 1
SIZE = 64
BOX_IDS = ("A", "B", "C")
BOX_CODES = {box: code for code, box in enumerate(BOX_IDS, 1)}
KINDS = ("e-stop", "trip", "fault")
KIND_CODES = {kind: code for code, kind in enumerate(KINDS, 1)}
_CREATOR, _EPOCH_S, _EPOCH_NS, _RATE, _HOLD_ALL, _COUNT, _IDS = 2, 3, 4, 5, 6, 7, 8
_SLOT0, _SLOT_SIZE = 16, 8
_PID, _BEAT, _SEQ, _COUNTER, _KIND, _TICK = range(6)
_COUNTERS = [_SLOT0 + _SLOT_SIZE * s + _COUNTER for s in range(len(BOX_IDS))]


class StationLinkError(RuntimeError):
    """No station block, or a block that is not one (of this version)."""


class Hold(NamedTuple):
    """The hold word: raises so far, and the latest one's box, kind and station tick
    (None while nothing was raised)."""

    counter: int
    box: str | None
    kind: str | None
    tick: int | None

    def to_dict(self) -> dict:
        return self._asdict()


class Raise(NamedTuple):
    """One box's raise: by ``box``, of ``kind``, at station ``tick``."""

    box: str
    kind: str
    tick: int

    def describe(self) -> str:
        return f"box {self.box} {self.kind}"


def _open(name: str, create: bool) -> shared_memory.SharedMemory:
    """Open the block without the resource tracker: it would unlink it when this process
    ends, behind the workers (and a backend restarted to adopt them)."""
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name, create=create, size=SIZE * 8 if create else 0, track=False)
    shm = shared_memory.SharedMemory(name, create=create, size=SIZE * 8 if create else 0)
    resource_tracker.unregister(shm._name, "shared_memory")  # noqa: SLF001 - see DESIGN §10
    return shm


def _check_boxes(box_ids) -> tuple[str, ...]:
    ids = tuple(box_ids)
    if not 1 <= len(ids) <= len(BOX_IDS) or len(set(ids)) != len(ids) or any(b not in BOX_IDS for b in ids):
        raise ValueError(f"a station has one to three distinct boxes of {', '.join(BOX_IDS)}; got {ids}")
    return ids


class StationLink:
    """A view of the station's block (see the module docstring)."""

    def __init__(self, name: str, shm: shared_memory.SharedMemory):
        self.name = name
        self._shm = shm
        self.values = np.ndarray((SIZE,), dtype=np.float64, buffer=shm.buf)
        self._raising = threading.Lock()        # one raise at a time in this process (loop, reading thread)

    # ---- creating and attaching ------------------------------------------------------------
    @classmethod
    def create(cls, name: str, rate_hz: float, box_ids, hold_all: bool) -> StationLink:
        """The station's block, created now, or the one of this name still in use.

        A block whose creator or any member worker is alive is kept, with its epoch
        (workers adopted across a backend restart tick there); it must be of this
        rate and these boxes. One left by a dead creator with no live member, or
        one that is not a station block of this version, is reclaimed.

        Raises
        ------
        ValueError
            Bad arguments, or a live block of another rate or other boxes.
        """
        ids = _check_boxes(box_ids)
        if not 1 <= rate_hz <= 10_000:
            raise ValueError("rate must be between 1 and 10000 Hz")
        if not isinstance(hold_all, bool):
            raise ValueError("hold_all is true or false")
        try:
            shm = _open(name, True)
        except FileExistsError:
            kept = cls._adopt(name, rate_hz, ids, hold_all)
            if kept is not None:
                return kept
            shm = _open(name, True)
        link = cls(name, shm)
        values = link.values
        values[:] = 0.0
        epoch = time.perf_counter_ns()
        values[1], values[_CREATOR] = VERSION, os.getpid()
        values[_EPOCH_S], values[_EPOCH_NS] = divmod(epoch, 1_000_000_000)
        values[_RATE], values[_HOLD_ALL], values[_COUNT] = rate_hz, float(hold_all), len(ids)
        values[_IDS:_IDS + len(ids)] = [BOX_CODES[b] for b in ids]
        values[0] = MAGIC                       # ready
        return link

    @classmethod
    def _adopt(cls, name: str, rate_hz: float, ids: tuple[str, ...], hold_all: bool) -> StationLink | None:
        """The existing block ``name`` if it is in use (this process becomes its creator and
        sets its policy to ``hold_all``), else None, the block unlinked."""
        shm = _open(name, False)
        if shm.size < SIZE * 8:
            shm.close()
            _unlink(name)
            return None
        link = cls(name, shm)
        if not (link.valid and link.in_use):
            link.close()
            _unlink(name)
            return None
        if link.rate_hz != rate_hz or link.box_ids != ids:
            rate, boxes = link.rate_hz, ", ".join(link.box_ids)
            link.close()
            raise ValueError(f"station block {name!r} is in use at {rate:g} Hz with boxes {boxes}: "
                             "stop its workers before changing the station")
        link.values[_CREATOR] = os.getpid()
        link.hold_all = hold_all
        return link

    @classmethod
    def attach(cls, name: str) -> StationLink:
        """Attach to the station block ``name`` (the backend created it)."""
        try:
            shm = _open(name, False)
        except FileNotFoundError:
            raise StationLinkError(f"no station block {name!r}: the backend creates it") from None
        if shm.size < SIZE * 8:
            shm.close()
            raise StationLinkError(f"{name!r} is not a station block")
        link = cls(name, shm)
        if not link.valid:
            link.close()
            raise StationLinkError(f"{name!r} is not a version-{VERSION} station block")
        return link

    @property
    def valid(self) -> bool:
        return self.values[0] == MAGIC and self.values[1] == VERSION

    @property
    def in_use(self) -> bool:
        """Whether its creator or any member worker is alive."""
        return pid_alive(int(self.values[_CREATOR])) or any(self.member_alive(b) for b in BOX_IDS)

    # ---- the clock and the policy -----------------------------------------------------------
    @property
    def epoch_ns(self) -> int:
        """The station's origin, a ``time.perf_counter_ns`` instant."""
        return int(self.values[_EPOCH_S]) * 1_000_000_000 + int(self.values[_EPOCH_NS])

    @property
    def rate_hz(self) -> float:
        return float(self.values[_RATE])

    @property
    def period_ns(self) -> int:
        """The tick's period, ns (as :class:`~control_worker.worker.clock.RealtimeClock` rounds it)."""
        return int(round(1e9 / self.rate_hz))

    @property
    def box_ids(self) -> tuple[str, ...]:
        count = int(self.values[_COUNT])
        return tuple(BOX_IDS[int(c) - 1] for c in self.values[_IDS:_IDS + count] if 1 <= c <= len(BOX_IDS))

    @property
    def hold_all(self) -> bool:
        """Whether a raise by one box holds every box (the backend sets it: admin only)."""
        return bool(self.values[_HOLD_ALL] != 0.0)

    @hold_all.setter
    def hold_all(self, value: bool) -> None:
        if not isinstance(value, bool):
            raise ValueError("hold_all is true or false")
        self.values[_HOLD_ALL] = float(value)

    def tick_now(self) -> int:
        """The station tick scheduled at or just before now."""
        return (time.perf_counter_ns() - self.epoch_ns) // self.period_ns

    def tick_of(self, time_s: float) -> int:
        """The station tick scheduled at or just before station time ``time_s`` (s since the epoch)."""
        return int(round(time_s * 1e9)) // self.period_ns

    # ---- members ------------------------------------------------------------------------------
    def _slot(self, box: str) -> int:
        if box not in BOX_IDS:
            raise ValueError(f"unknown box {box!r}; use {', '.join(BOX_IDS)}")
        return _SLOT0 + _SLOT_SIZE * BOX_IDS.index(box)

    def join(self, box: str, pid: int | None = None) -> None:
        """Box ``box``'s worker (``pid``, default this process) is a member; refused while
        another live worker is, or for a box not in the station."""
        if box not in self.box_ids:
            raise ValueError(f"box {box!r} is not in station {self.name!r} (boxes: {', '.join(self.box_ids)})")
        slot = self._slot(box)
        pid = os.getpid() if pid is None else pid
        present = int(self.values[slot + _PID])
        if present not in (0, pid) and pid_alive(present):
            raise ValueError(f"box {box} of station {self.name!r} already has a live worker, pid {present}")
        self.values[slot + _PID] = pid

    def leave(self, box: str) -> None:
        self.values[self._slot(box) + _PID] = 0.0

    def beat(self, box: str) -> None:
        """One tick of box ``box``'s member run."""
        self.values[self._slot(box) + _BEAT] += 1.0

    def member_pid(self, box: str) -> int:
        return int(self.values[self._slot(box) + _PID])

    def member_beats(self, box: str) -> int:
        return int(self.values[self._slot(box) + _BEAT])

    def member_alive(self, box: str) -> bool:
        return pid_alive(self.member_pid(box))

    # ---- the hold word ------------------------------------------------------------------------
    def raise_hold(self, box: str, kind: str, tick: int) -> None:
        """Box ``box`` raises the hold (``kind`` e-stop, trip or fault, at station ``tick``):
        a few stores, no waiting on another process."""
        if kind not in KIND_CODES:
            raise ValueError(f"unknown kind {kind!r}; use {', '.join(KINDS)}")
        slot, values = self._slot(box), self.values
        with self._raising:
            values[slot + _SEQ] += 1.0
            values[slot + _KIND] = KIND_CODES[kind]
            values[slot + _TICK] = tick
            values[slot + _COUNTER] += 1.0
            values[slot + _SEQ] += 1.0

    def counters(self) -> tuple[int, ...]:
        """Each box's raise counter, in ``BOX_IDS`` order (one copy: cheap enough for every tick)."""
        return tuple(int(c) for c in self.values[_COUNTERS])

    def raised(self, box: str) -> Raise | None:
        """Box ``box``'s last raise (None if it never raised)."""
        slot = self._slot(box)
        copy = read_consistent(self.values, slot + _SEQ, slice(slot + _COUNTER, slot + _TICK + 1),
                               budget_s=0.01)
        if copy is None:                # a writer descheduled mid-raise for 10 ms: read it as it is
            copy = self.values[slot + _COUNTER:slot + _TICK + 1].copy()
        counter, kind, tick = copy
        if counter == 0:
            return None
        return Raise(box, KINDS[int(kind) - 1] if 1 <= kind <= len(KINDS) else "fault", int(tick))

    def hold(self) -> Hold:
        """The hold word: the raises counted so far and the latest raise (the latest tick;
        on the same tick the first box in id order)."""
        counter = sum(self.counters())
        raises = [r for r in (self.raised(b) for b in BOX_IDS) if r is not None]
        if not raises:
            return Hold(counter, None, None, None)
        latest = max(raises, key=lambda r: (r.tick, -BOX_IDS.index(r.box)))
        return Hold(counter, latest.box, latest.kind, latest.tick)

    def member(self, box: str) -> StationMember:
        """Box ``box``'s worker's side of the link (joins the station)."""
        return StationMember(self, box)

    # ---- the end ------------------------------------------------------------------------------
    def close(self) -> None:
        self.values = None
        self._shm.close()

    def unlink(self) -> None:
        """Remove the block's name (the backend's, when its station is gone); views stay valid."""
        _unlink(self.name)


class StationMember:
    """A box's worker in the station: it raises in its own slot and, once a tick, takes
    the raises of the other boxes it has not seen yet."""

    def __init__(self, link: StationLink, box: str):
        link.join(box)
        self.link, self.box = link, box
        self._seen = link.counters()         # raises before this worker joined are not its to act on

    def raise_hold(self, kind: str) -> None:
        self.link.raise_hold(self.box, kind, self.link.tick_now())

    def new_raises(self) -> list[Raise]:
        """The other boxes' raises since the last look (one per box: its latest)."""
        counters = self.link.counters()
        if counters == self._seen:
            return []
        changed = [b for b, now, seen in zip(BOX_IDS, counters, self._seen) if now != seen and b != self.box]
        self._seen = counters
        return [r for r in (self.link.raised(b) for b in changed) if r is not None]

    def beat(self) -> None:
        self.link.beat(self.box)

    def leave(self) -> None:
        self.link.leave(self.box)


def _unlink(name: str) -> None:
    try:
        _posixshmem.shm_unlink("/" + name)
    except FileNotFoundError:
        pass
