"""Real-time scheduling for the loop processes, when the OS permits (DESIGN §10).

``SCHED_FIFO`` lets the loop preempt the backend and everything else of normal
priority the moment its sleep ends; pinning it to one CPU keeps its cache warm
and the other processes off that core's run queue. Linux's real-time
throttling (95 % by default) still reserves time for the rest, and the loop
sleeps most of each period anyway. Refused (no privilege, no such CPU): the
process runs at normal priority and says so.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


def apply(priority: int, cpu: int | None) -> str:
    """Try SCHED_FIFO at ``priority`` (0: leave the policy) and pin to ``cpu``
    (negative counts from the last CPU; None: leave the affinity). Returns what took effect."""
    done = []
    cpus = sorted(os.sched_getaffinity(0))
    if cpu is not None and len(cpus) > 1:
        chosen = cpus[cpu] if -len(cpus) <= cpu < len(cpus) else None
        if chosen is None:
            log.warning("no CPU %d among %s: affinity unchanged", cpu, cpus)
        else:
            os.sched_setaffinity(0, {chosen})
            done.append(f"cpu {chosen}")
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            done.append(f"SCHED_FIFO {priority}")
        except (PermissionError, OSError) as exc:
            log.warning("real-time priority refused (%s): running at normal priority", exc)
    return ", ".join(done) or "normal scheduling"
