"""``lbcb-om bench --only gateway`` runs with short settings and prints its keys."""

from __future__ import annotations

import json

import numpy as np

import pytest

from backend.cli import main
from backend.gateway.bench import LOAD_PROCESSES, CpuLoad, _targets, check_load
from control_worker.benchmark_conditions import BenchmarkConditionNotMet

SERVED = ("text_overhead_p50_ms", "text_overhead_p95_ms", "binary_overhead_p50_ms", "binary_overhead_p95_ms",
          "text_step_p50_ms", "text_step_p95_ms", "binary_step_p50_ms", "binary_step_p95_ms", "motion_p50_ms")
LOADED = tuple(key.replace("_p", "_loaded_p") for key in SERVED)
KEYS = (*SERVED, *LOADED, "text_protocol_p50_ms", "text_protocol_p95_ms", "binary_protocol_p50_ms",
        "binary_protocol_p95_ms", "load_cpus_busy", "load_runnable_mean", "load_window_s")


def _bench(args: list[str]) -> int:
    """``lbcb-om bench --only gateway --seconds 1`` and ``args``: 0, or 1 only when the spinners
    could not get their share of a machine the test suite itself keeps busy (the loaded figures
    are then refused, as they must be: ``check_load``'s own tests; the keys are printed all the
    same)."""
    return main(["bench", "--only", "gateway", "--seconds", "1", *args])


def _refused_only_for_a_crowded_machine(figures: dict) -> bool:
    return figures.get("condition_not_met", "").startswith(
        "the gateway's loaded figures are not of a loaded machine: the 4 spinning processes kept")


def test_the_gateway_benchmark_prints_its_keys(capsys):
    code = _bench(["--json"])
    figures = json.loads(capsys.readouterr().out)["gateway"]
    assert code == 0 or (code == 1 and _refused_only_for_a_crowded_machine(figures)), figures
    assert figures["steps"] == 20
    for key in KEYS:
        assert figures[key] >= 0.0, key
    assert figures["binary_overhead_p50_ms"] <= figures["binary_overhead_p95_ms"]
    # the overhead is each step's time less its motion, which took some time
    for loaded in ("", "_loaded"):
        assert figures[f"motion{loaded}_p50_ms"] > 0.0
        for protocol in ("text", "binary"):
            for q in ("p50", "p95"):
                assert figures[f"{protocol}_overhead{loaded}_{q}_ms"] < figures[f"{protocol}_step{loaded}_{q}_ms"]
    # the load is stated, and it happened (else the benchmark would have failed)
    assert figures["load_processes"] == LOAD_PROCESSES and figures["load_nice"] == 0
    assert figures["load_runnable_mean"] >= LOAD_PROCESSES
    assert len(figures["load_average_loaded"]) == 3 and len(figures["load_average"]) == 3
    assert set(figures["served_scheduling"]) == {"serve", "gateway", "worker"}


def test_the_table_names_every_key(capsys):
    code = _bench([])
    out = capsys.readouterr().out
    assert code == 0 or (code == 1 and "the 4 spinning processes kept" in out), out
    assert out.startswith("gateway\n")
    for key in KEYS:
        assert key in out


def test_every_step_of_the_benchmark_moves():
    """A target equal to the one before (or to the opening pose) is no step for the binary
    protocol: its motion would be missing (500 steps once lost 4 around the sine's peaks)."""
    for steps in range(20, 1001):
        targets = _targets(steps)
        assert len(targets) == steps and np.all(targets != 0.0) and np.all(np.diff(targets) != 0.0), steps


def _load(**changes) -> dict:
    return {"load_processes": 4, "load_cpus_busy": 1.5, "load_runnable_mean": 6.0, **changes}


@pytest.mark.parametrize("shortfall, reason", [
    ({"load_cpus_busy": 0.05}, "kept 0.05 CPUs busy"),
    ({"load_runnable_mean": 2.5}, "2.5 tasks runnable on average, fewer than 4"),
    ({"load_runnable_mean": float("nan")}, "nan tasks runnable"),
])
def test_loaded_figures_without_the_load_are_refused(shortfall, reason):
    """The loaded figures count only if the spinning processes ran and the run queue held them."""
    check_load(_load())
    with pytest.raises(BenchmarkConditionNotMet, match=reason) as refused:
        check_load(_load(**shortfall), {"steps": 20})
    assert refused.value.figures == {"steps": 20}


def test_the_load_ends_with_its_block():
    with CpuLoad(2) as load:
        children = list(load.children)
        assert all(child.poll() is None for child in children)
    assert all(child.poll() is not None for child in children)
