"""``lbcb-om bench``: the named benchmarks run and report the keys they document.

Figures are not judged here (a shared machine makes timed assertions flaky);
only that they are there, positive, and say which kernels they measured.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time

from backend.cli import main
from control_worker import compiled


def test_kinematics_and_sim_report_their_figures_as_json(capsys):
    assert main(["bench", "--only", "kinematics", "sim", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    kinematics, sim = figures["kinematics"], figures["sim"]
    assert {"fk_us_per_call", "fk_reference_us_per_call", "fsolve_us_per_call", "speedup_vs_fsolve",
            "batch_poses_per_s"} <= set(kinematics)
    assert all(kinematics[k] > 0 for k in ("fk_us_per_call", "fsolve_us_per_call", "batch_poses_per_s"))
    assert kinematics["fsolve_worst_residual_m"] <= 1e-9          # the baseline solved the same problem
    assert sim["ticks_per_s"] > 0 and sim["ticks"] >= 30_000
    expected = "python" if compiled.kernel("KinematicsCore") is None else "compiled"
    assert kinematics["kernels"] == sim["kernels"] == expected
    for name in ("kinematics", "sim"):                            # the machine's load beside the figures
        assert len(figures[name]["load_average"]) == 3 and figures[name]["cpu_count"] == os.cpu_count()


def _bench(monkeypatch, benchmark, loads):
    """``bench_cmd`` with ``sim`` replaced by ``benchmark`` and the load read as ``loads`` say,
    each reading recorded in ``calls`` after the benchmark's own entries."""
    from backend.cli import bench_cmd

    calls = []
    monkeypatch.setitem(bench_cmd.BENCHMARKS, "sim", lambda: benchmark(calls))
    readings = iter(loads)

    def machine_load():
        calls.append("load read")
        return next(readings)

    monkeypatch.setattr(bench_cmd, "machine_load", machine_load)
    return calls


def test_every_benchmark_prints_the_load_average_and_cpu_count_taken_as_it_ends(monkeypatch, capsys):
    def benchmark(calls):
        calls.append("benchmark ran")
        return {"ticks_per_s": 5}

    calls = _bench(monkeypatch, benchmark, [{"load_average": [1.5, 1.25, 1.0], "cpu_count": 2}] * 2)
    assert main(["bench", "--only", "sim"]) == 0
    out = capsys.readouterr().out
    assert "ticks_per_s" in out and "load_average" in out and "[1.5, 1.25, 1.0]" in out and "cpu_count" in out
    assert main(["bench", "--only", "sim", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["sim"] == {"ticks_per_s": 5, "load_average": [1.5, 1.25, 1.0],
                                                          "cpu_count": 2}
    assert calls == ["benchmark ran", "load read"] * 2            # after the benchmark: its load


def test_a_benchmark_whose_condition_failed_prints_the_load_too(monkeypatch, capsys):
    from control_worker.benchmark_conditions import BenchmarkConditionNotMet

    def benchmark(calls):
        calls.append("benchmark ran")
        raise BenchmarkConditionNotMet("0 of 50 clients connected", {"p95_ms_50": 3.0})

    calls = _bench(monkeypatch, benchmark, [{"load_average": [9.0, 5.0, 2.0], "cpu_count": 2}])
    assert main(["bench", "--only", "sim", "--json"]) == 1
    captured = capsys.readouterr()
    assert json.loads(captured.out)["sim"] == {"p95_ms_50": 3.0, "load_average": [9.0, 5.0, 2.0], "cpu_count": 2,
                                               "condition_not_met": "0 of 50 clients connected"}
    assert "0 of 50 clients connected" in captured.err
    assert calls == ["benchmark ran", "load read"]


def test_the_machine_load_is_the_load_average_and_cpu_count():
    from control_worker.benchmark_conditions import machine_load

    load = machine_load()
    assert set(load) == {"load_average", "cpu_count"} and load["cpu_count"] == os.cpu_count() >= 1
    assert len(load["load_average"]) == 3 and all(x >= 0 for x in load["load_average"])


def test_specimens_bench_reports_the_cost_of_respond():
    """A reduced run: µs per ``respond()`` of each nonlinear specimen, registered in ``lbcb-om bench``."""
    from backend.cli import bench_cmd
    from control_worker import benchmarks

    assert bench_cmd.BENCHMARKS["specimens"] is benchmarks.specimens
    figures = benchmarks.specimens(calls=500, repeats=2)
    assert figures["calls"] == 500
    assert figures["rc_pier_respond_us"] > 0 and figures["bolted_angle_column_respond_us"] > 0


def test_bad_bench_arguments_are_refused(capsys):
    for argv in (["bench", "--only", "no-such"], ["bench", "--seconds", "-1", "--only", "sim"]):
        try:
            code = main(argv)
        except SystemExit as exc:            # argparse refuses an unknown name
            code = exc.code
        except ValueError:
            code = 2
        assert code != 0, argv
    capsys.readouterr()


def test_estop_bench_reports_quiet_and_flooded_latencies(monkeypatch):
    """A reduced run (a few e-stops, a small flood) of the real serve: the keys it documents.

    The flood's floors are lowered: its clients run at nice 19, and beside other tests
    (in parallel) they reach a fraction of their rate; whether the benchmark refuses a
    flood below its floors is tested in test_benchmark_conditions.py."""
    from backend import benchmarks
    from backend.cli import bench_cmd

    for floor in ("FLOOD_LOGINS_FLOOR", "FLOOD_VIEWERS_FLOOR"):
        monkeypatch.setattr(benchmarks, floor, 0.05)
    # five viewers each open a history after a second of samples: in the two flooded
    # e-stops' window there may be none (histories_per_s 0.0 happened)
    monkeypatch.setattr(benchmarks, "FLOOD_HISTORIES_FLOOR", 0.0)

    assert bench_cmd.BENCHMARKS["estop"] is benchmarks.estop
    figures = benchmarks.estop(stops=4, viewers=5, logins_per_s=5.0, history_s=2.0)
    assert {"estop_p50_ms", "estop_p95_ms", "estop_p95_ms_flood"} <= set(figures)
    assert figures["stops"] == 4 and figures["stops_flood"] >= 2
    for key in ("estop_p50_ms", "estop_p95_ms", "estop_p95_ms_flood"):
        # each e-stop was seen in shared memory (a miss counts as the whole timeout)
        assert 0 < figures[key] < benchmarks.ESTOP_TIMEOUT_S * 1e3, (key, figures)


class _Terminal(io.StringIO):
    """A stderr that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def _two_benchmarks(monkeypatch, second=None):
    """``sim`` then ``kinematics``, each a quarter second (the bar redraws ten times a second);
    ``second`` replaces the second one."""
    from backend.cli import bench_cmd

    def benchmark(figure):
        def run():
            time.sleep(0.25)
            return {"figure": figure}
        return run

    monkeypatch.setitem(bench_cmd.BENCHMARKS, "sim", benchmark(1))
    monkeypatch.setitem(bench_cmd.BENCHMARKS, "kinematics", second or benchmark(2))
    monkeypatch.setattr(bench_cmd, "machine_load", lambda: {"cpu_count": 2})


def _table(name: str, figure: int) -> str:
    """What ``bench`` prints for one of :func:`_two_benchmarks`."""
    return f"{name}\n  {'figure':34s} {figure}\n  {'cpu_count':34s} 2\n"


def test_on_a_terminal_a_bar_names_the_running_benchmark_and_stdout_is_unchanged(monkeypatch, capsys):
    _two_benchmarks(monkeypatch)
    argv = ["bench", "--only", "sim", "kinematics"]
    assert main(argv) == 0
    plain = capsys.readouterr()
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    assert main(argv) == 0
    assert capsys.readouterr().out == plain.out == _table("sim", 1) + _table("kinematics", 2)
    drawn = terminal.getvalue()
    assert "bench sim (1 of 2)" in drawn and "bench kinematics (2 of 2)" in drawn and "left" in drawn
    assert plain.err == ""
    terminal.seek(0)
    terminal.truncate()
    assert main([*argv, "--json"]) == 0                      # --json: no bar, the same document
    assert json.loads(capsys.readouterr().out) == {"sim": {"figure": 1, "cpu_count": 2},
                                                   "kinematics": {"figure": 2, "cpu_count": 2}}
    assert terminal.getvalue() == ""


def test_ctrl_c_prints_the_benchmarks_done_and_exits_130(monkeypatch, capsys):
    def interrupted():
        raise KeyboardInterrupt

    _two_benchmarks(monkeypatch, second=interrupted)
    assert main(["bench", "--only", "sim", "kinematics"]) == 130
    captured = capsys.readouterr()
    assert captured.out == _table("sim", 1)
    assert captured.err == "lbcb-om bench: interrupted after 1 of 2 benchmarks\n"
    assert main(["bench", "--only", "sim", "kinematics", "--json"]) == 130
    captured = capsys.readouterr()
    assert json.loads(captured.out) == {"sim": {"figure": 1, "cpu_count": 2}, "interrupted": True}
    assert captured.err == "lbcb-om bench: interrupted after 1 of 2 benchmarks\n"
