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


def test_the_worker_the_backend_starts_runs_at_the_niceness_the_backend_was_started_at(tmp_path):
    # The backend lowers its own niceness; the worker (whose virtual-clock loop runs flat out while
    # the box moves) is handed back the one the backend was started at, and takes it.
    result = _in_child(
        "import json, os, subprocess, sys, types\n"
        "from backend.core import scheduling\n"
        "from backend.runtime.supervisor import WorkerSupervisor\n"
        "before = os.getpriority(os.PRIO_PROCESS, 0)\n"
        "scheduling.raise_priority(0, scheduling.NICE_RAISE)\n"
        "from pathlib import Path\n"
        "settings = types.SimpleNamespace(worker_config_path='c.json', socket_path='s', shm_name='m',\n"
        "    journal_dir='j', data_dir=Path('d'), worker_clock='virtual', worker_rate_hz=1000.0)\n"
        "command = WorkerSupervisor(settings).command()\n"
        "nice = command[command.index('--niceness') + 1] if '--niceness' in command else None\n"
        "child = subprocess.run([sys.executable, '-c', 'import os, sys; from control_worker.__main__ import "
        "build_parser, apply_niceness; apply_niceness(build_parser().parse_args(sys.argv[1:]).niceness); "
        "print(os.getpriority(os.PRIO_PROCESS, 0))', *command[command.index('--config'):]],\n"
        "    capture_output=True, text=True, check=True)\n"
        "print(json.dumps({'before': before, 'now': os.getpriority(os.PRIO_PROCESS, 0), 'passed': nice,\n"
        "    'worker': int(child.stdout.split()[-1])}))\n")
    if result["now"] == result["before"]:                      # not permitted here: nothing passed
        assert result["passed"] is None and result["worker"] == result["before"]
    else:
        assert result["passed"] == str(result["before"]) and result["worker"] == result["before"]


def test_a_niceness_out_of_range_is_refused_by_the_worker():
    done = subprocess.run([sys.executable, "-m", "control_worker", "--niceness", "25"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 2 and "--niceness" in done.stderr
