"""``lbcb-om bench``: the named benchmarks run and report the keys they document.

Figures are not judged here (a shared machine makes timed assertions flaky);
only that they are there, positive, and say which kernels they measured.
"""

from __future__ import annotations

import json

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


def test_estop_bench_reports_quiet_and_flooded_latencies():
    """A reduced run (a few e-stops, a small flood) of the real serve: the keys it documents."""
    from backend import benchmarks
    from backend.cli import bench_cmd

    assert bench_cmd.BENCHMARKS["estop"] is benchmarks.estop
    figures = benchmarks.estop(stops=4, viewers=5, logins_per_s=5.0, history_s=2.0)
    assert {"estop_p50_ms", "estop_p95_ms", "estop_p95_ms_flood"} <= set(figures)
    assert figures["stops"] == 4 and figures["stops_flood"] >= 2
    for key in ("estop_p50_ms", "estop_p95_ms", "estop_p95_ms_flood"):
        # each e-stop was seen in shared memory (a miss counts as the whole timeout)
        assert 0 < figures[key] < benchmarks.ESTOP_TIMEOUT_S * 1e3, (key, figures)
