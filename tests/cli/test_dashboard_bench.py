"""``lbcb-om bench --only dashboard``: the browser benchmark runs (short) and reports its keys.

Figures are not judged (a shared machine makes timed assertions flaky), only that they
were measured: the charts were redrawn, the page loaded, and it came back after the
backend restarted.
"""

from __future__ import annotations

import json

import pytest

from backend import dashboard_bench
from backend.cli import bench_cmd, main


def test_dashboard_bench_reports_chart_rate_page_load_and_reconnect(capsys):
    if not dashboard_bench.CHROMIUM.exists():
        pytest.skip(f"{dashboard_bench.CHROMIUM} is missing (apt install chromium fonts-liberation)")
    assert bench_cmd.BENCHMARKS["dashboard"] is dashboard_bench.dashboard
    assert main(["bench", "--only", "dashboard", "--seconds", "12", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)["dashboard"]
    assert {"chart_updates_per_s", "page_load_ms", "reconnect_s"} <= set(figures)
    assert figures["chart_updates_per_s"] > 0 and figures["samples_per_s"] > 0
    assert figures["page_load_ms"] > 0
    assert 0 < figures["reconnect_s"] < dashboard_bench.READY_TIMEOUT_MS / 1e3
