"""Whether a process is alive (to tell a stale segment, plant or worker from a live one),
ending a child process politely, and a thread's real-time priority (the worker's loop and
channel, the gateway process: one call for both)."""

from __future__ import annotations

import os
import signal
import subprocess


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except (OSError, IndexError):
        return True


def terminate(process: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM a running child, SIGKILL it if it is still there after ``timeout_s``; reaped."""
    if process.poll() is not None:
        return
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def fifo_this_thread(priority: int) -> bool:
    """``SCHED_FIFO`` at ``priority`` for the calling thread only (Linux schedules threads one
    by one: pid 0 is the caller; the threads it starts afterwards inherit it). False, and
    nothing changed, when refused or ``priority`` is 0."""
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True
