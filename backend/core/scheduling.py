"""The priority of the processes and threads on a remote step's path, when the OS permits.

The worker's loop runs at ``SCHED_FIFO`` (50 by default) and its channel's threads just
below it (45: ``control_worker/worker/realtime.py``). A remote step also crosses the
gateway process and the backend's gateway link: at normal priority, on a loaded machine,
each hop waits for a CPU behind every other runnable process (a step's overhead went from
2 to 36 ms at p50 under a load of 9). Here they are raised, below the worker:

- the gateway process: ``SCHED_FIFO`` at :data:`GATEWAY_FIFO_PRIORITY` (it only parses
  bounded messages and waits on sockets);
- the backend process: :data:`NICE_RAISE` steps of niceness above what it was started at
  (0 → -10; a backend started under ``nice -n 19`` keeps its place below its peers at 9),
  not real time (its event loop, its database and a hybrid run's numerics may run for long;
  at real-time priority they would starve everything of normal priority on their CPU, and
  real-time throttling may be off);
- the control worker the backend starts: back at the niceness the backend was started at
  (:data:`started_niceness`, the worker's ``--niceness``): on the real clock it takes its
  own real-time priority; on the virtual clock its loop runs flat out while the box moves,
  and must not take more of the machine than it did before the backend raised its own.

Refused (no privilege): the next fallback, and a warning says so; the box never depends
on it (the worker's own limits and holds do not).
"""

from __future__ import annotations

import logging
import os

from control_worker.processes import fifo_this_thread

log = logging.getLogger(__name__)

#: Below the worker's channel (45) and loop (50) at their defaults; above normal work.
GATEWAY_FIFO_PRIORITY = 20
#: How far the backend's niceness is lowered (-20 highest, 0 normal): a larger CPU share and
#: prompter wake-ups than the work it was started among.
NICE_RAISE = 10


#: The niceness the process had before :func:`nice_this_thread` lowered it (None: never lowered).
started_niceness: int | None = None


def nice_this_thread(steps: int) -> int | None:
    """The calling thread's niceness lowered by ``steps`` (at most to -20), inherited as
    :func:`fifo_this_thread`'s: the new niceness, or None, and nothing changed, when refused.
    The niceness before is kept in :data:`started_niceness`."""
    global started_niceness
    before = os.getpriority(os.PRIO_PROCESS, 0)
    nice = max(-20, before - steps)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except (PermissionError, OSError):
        return None
    if started_niceness is None:
        started_niceness = before
    return nice


def raise_priority(priority: int, nice_steps: int) -> str:
    """``SCHED_FIFO`` at ``priority`` (0: skip), else the niceness lowered by ``nice_steps``
    (0: skip), for the calling thread and what it starts afterwards; call it before the
    process starts its threads. Returns what took effect, ``"normal scheduling"`` when
    everything was refused or skipped (each refusal logged as a warning)."""
    if fifo_this_thread(priority):
        return f"SCHED_FIFO {priority}"
    refused = [f"real-time priority {priority}"] if priority > 0 else []
    if nice_steps > 0:
        nice = nice_this_thread(nice_steps)
        if nice is not None:
            if refused:
                log.warning("%s refused: nice %d instead", refused[0], nice)
            return f"nice {nice}"
        refused.append(f"a niceness {nice_steps} lower")
    if refused:
        log.warning("%s refused: running at normal priority", " and ".join(refused))
    return "normal scheduling"
