"""``lbcb-om bench --only gateway`` runs with short settings and prints its keys."""

from __future__ import annotations

import json

import numpy as np

from backend.cli import main
from backend.gateway.bench import _targets

KEYS = ("text_overhead_p50_ms", "text_overhead_p95_ms", "binary_overhead_p50_ms", "binary_overhead_p95_ms",
        "text_protocol_p50_ms", "text_protocol_p95_ms", "binary_protocol_p50_ms", "binary_protocol_p95_ms",
        "text_step_p50_ms", "text_step_p95_ms", "binary_step_p50_ms", "binary_step_p95_ms", "motion_p50_ms")


def test_the_gateway_benchmark_prints_its_keys(capsys):
    assert main(["bench", "--only", "gateway", "--seconds", "1", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)["gateway"]
    assert figures["steps"] == 20
    for key in KEYS:
        assert figures[key] >= 0.0, key
    assert figures["binary_overhead_p50_ms"] <= figures["binary_overhead_p95_ms"]
    # the overhead is each step's time less its motion, which took some time
    assert figures["motion_p50_ms"] > 0.0
    for protocol in ("text", "binary"):
        for q in ("p50", "p95"):
            assert figures[f"{protocol}_overhead_{q}_ms"] < figures[f"{protocol}_step_{q}_ms"]


def test_the_table_names_every_key(capsys):
    assert main(["bench", "--only", "gateway", "--seconds", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("gateway\n")
    for key in KEYS:
        assert key in out


def test_every_step_of_the_benchmark_moves():
    """A target equal to the one before (or to the opening pose) is no step for the binary
    protocol: its motion would be missing (500 steps once lost 4 around the sine's peaks)."""
    for steps in range(20, 1001):
        targets = _targets(steps)
        assert len(targets) == steps and np.all(targets != 0.0) and np.all(np.diff(targets) != 0.0), steps
