"""``lbcb-om bench --only gateway`` runs with short settings and prints its keys."""

from __future__ import annotations

import json

from backend.cli import main

KEYS = ("text_overhead_p50_ms", "text_overhead_p95_ms", "binary_overhead_p50_ms", "binary_overhead_p95_ms",
        "text_protocol_p50_ms", "text_protocol_p95_ms", "binary_protocol_p50_ms", "binary_protocol_p95_ms")


def test_the_gateway_benchmark_prints_its_keys(capsys):
    assert main(["bench", "--only", "gateway", "--seconds", "1", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)["gateway"]
    assert figures["steps"] == 20
    for key in KEYS:
        assert figures[key] >= 0.0, key
    assert figures["binary_overhead_p50_ms"] <= figures["binary_overhead_p95_ms"]


def test_the_table_names_every_key(capsys):
    assert main(["bench", "--only", "gateway", "--seconds", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("gateway\n")
    for key in KEYS:
        assert key in out
