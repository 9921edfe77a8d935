"""``lbcb-om bench --only dashboard``: the browser benchmark runs (short) and prints its keys.

Figures are not judged (a shared machine makes timed assertions flaky), only that they
were measured: the charts were redrawn, the page loaded, and it came back after the
backend restarted. The command runs in its own process, as a user runs it (and apart
from any event loop the browser tests' Playwright keeps in this one).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from backend import dashboard_bench
from backend.cli import bench_cmd

TIMEOUT_S = 240


def test_dashboard_bench_reports_chart_rate_page_load_and_reconnect():
    if not dashboard_bench.CHROMIUM.exists():
        pytest.skip(f"{dashboard_bench.CHROMIUM} is missing (apt install chromium fonts-liberation)")
    assert bench_cmd.BENCHMARKS["dashboard"] is dashboard_bench.dashboard
    done = subprocess.run([sys.executable, "-m", "backend.cli", "bench", "--only", "dashboard", "--seconds", "12",
                           "--json"], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert done.returncode == 0, done.stderr[-2000:]
    figures = json.loads(done.stdout)["dashboard"]
    assert {"chart_updates_per_s", "page_load_ms", "reconnect_s"} <= set(figures)
    assert figures["chart_updates_per_s"] > 0 and figures["samples_per_s"] > 0
    assert figures["page_load_ms"] > 0
    assert 0 < figures["reconnect_s"] < dashboard_bench.READY_TIMEOUT_MS / 1e3
