"""The step path's priorities (``backend.core.scheduling``): what the OS permits takes effect, a
refusal falls back to the next choice and says so, and nothing else changes."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from backend.core import scheduling


def _in_child(code: str) -> dict:
    """Run ``code`` (which prints one JSON line) in a fresh interpreter at nice 0 where permitted:
    the test process keeps its own scheduling."""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          preexec_fn=lambda: _try_nice(0))
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _try_nice(value: int) -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, value)
    except OSError:
        pass


def _real_time_permitted() -> bool:
    """Whether this machine lets a process take ``SCHED_FIFO`` (asked in a child)."""
    done = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, "
                           f"os.sched_param({scheduling.GATEWAY_FIFO_PRIORITY}))"], capture_output=True, timeout=60)
    return done.returncode == 0


@pytest.mark.skipif(not _real_time_permitted(), reason="real-time priority not permitted here")
def test_the_gateway_runs_real_time_and_its_threads_inherit_it():
    result = _in_child(
        "import json, os, threading\n"
        "from backend.core import scheduling\n"
        "taken = scheduling.raise_priority(scheduling.GATEWAY_FIFO_PRIORITY, scheduling.NICE_RAISE)\n"
        "seen = {}\n"
        "thread = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0),"
        " priority=os.sched_getparam(0).sched_priority))\n"
        "thread.start(); thread.join()\n"
        "print(json.dumps({'taken': taken, **seen}))\n")
    assert result == {"taken": f"SCHED_FIFO {scheduling.GATEWAY_FIFO_PRIORITY}", "policy": os.SCHED_FIFO,
                      "priority": scheduling.GATEWAY_FIFO_PRIORITY}


def test_the_backend_is_niced_relative_to_where_it_started():
    result = _in_child(
        "import json, os\n"
        "from backend.core import scheduling\n"
        "before = os.getpriority(os.PRIO_PROCESS, 0)\n"
        "taken = scheduling.raise_priority(0, scheduling.NICE_RAISE)\n"
        "print(json.dumps({'before': before, 'taken': taken, 'after': os.getpriority(os.PRIO_PROCESS, 0),"
        " 'policy': os.sched_getscheduler(0)}))\n")
    assert result["policy"] == os.SCHED_OTHER                  # never real time for the backend
    if result["taken"] == "normal scheduling":                 # not permitted here: nothing changed
        assert result["after"] == result["before"]
    else:
        assert result["after"] == max(-20, result["before"] - scheduling.NICE_RAISE)
        assert result["taken"] == f"nice {result['after']}"


def test_a_refused_real_time_priority_falls_back_to_a_niceness(monkeypatch, caplog):
    set_to = []

    def refuse(*args):
        raise PermissionError("not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "getpriority", lambda which, who: 5)
    monkeypatch.setattr(os, "setpriority", lambda which, who, value: set_to.append(value))
    assert scheduling.raise_priority(20, 10) == "nice -5"
    assert set_to == [-5]
    assert "real-time priority 20 refused: nice -5 instead" in caplog.text


def test_everything_refused_is_normal_scheduling_and_said(monkeypatch, caplog):
    def refuse(*args):
        raise PermissionError("not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    monkeypatch.setattr(os, "getpriority", lambda which, who: 0)
    monkeypatch.setattr(os, "setpriority", refuse)
    assert scheduling.raise_priority(20, 10) == "normal scheduling"
    assert "real-time priority 20 and a niceness 10 lower refused: running at normal priority" in caplog.text


def test_nothing_asked_changes_nothing(monkeypatch, caplog):
    def untouched(*args):
        raise AssertionError("scheduling changed")

    monkeypatch.setattr(os, "sched_setscheduler", untouched)
    monkeypatch.setattr(os, "setpriority", untouched)
    assert scheduling.raise_priority(0, 0) == "normal scheduling"
    assert caplog.text == ""
