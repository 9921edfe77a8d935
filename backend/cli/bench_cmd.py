"""``lbcb-om bench``: run named benchmarks and print their figures.

On a terminal (not ``--json``) a bar on stderr counts the benchmarks, naming the
one running. Ctrl-C stops at once: the benchmarks done are printed (with
``--json``, the document of those done with ``"interrupted": true``), one line
on stderr says how many, and the command exits 130.
"""

from __future__ import annotations

import json
import sys

from backend.benchmarks import BENCHMARKS as BACKEND_BENCHMARKS
from backend.cli.progress import progress_bar, say_interrupted
from backend.dashboard_bench import dashboard
from backend.export_bench import export
from backend.gateway.bench import gateway
from backend.hybrid.bridge_bench import bridge
from backend.hybrid.continuous_bench import continuous
from backend.telemetry_fairness_bench import telemetry_fairness
from control_worker.benchmark_conditions import BenchmarkConditionNotMet, machine_load
from control_worker.benchmarks import BENCHMARKS as CORE_BENCHMARKS

BENCHMARKS = {**CORE_BENCHMARKS, **BACKEND_BENCHMARKS, "dashboard": dashboard, "gateway": gateway,
              "bridge": bridge, "continuous": continuous, "telemetry_fairness": telemetry_fairness,
              "export": export}


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="run benchmarks and print figures",
                                   description="Benchmarks: " + ", ".join(BENCHMARKS))
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), metavar="NAME",
                        help=f"run only these ({', '.join(BENCHMARKS)})")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="real-time benchmarks: 'loop' runs this long, 'telemetry' measures each "
                             "client count for a sixth of it, 'estop' takes one e-stop per 3 s of it "
                             "quiet and as many flooded, 4-40, 'dashboard' counts chart updates for a "
                             "sixth of it, 'gateway' takes 20 steps per second of it, 20-1000, each "
                             "quiet and again under load (default 60)")
    parser.set_defaults(run=run)


def _call(name: str, seconds: float) -> dict:
    if name == "loop":
        return BENCHMARKS[name](seconds=seconds)
    if name == "telemetry":
        return BENCHMARKS[name](seconds=max(2.0, seconds / 6))
    if name == "estop":
        return BENCHMARKS[name](stops=max(4, min(40, round(seconds / 3))))
    if name == "dashboard":
        return BENCHMARKS[name](seconds=max(2.0, seconds / 6))
    if name == "telemetry_fairness":
        return BENCHMARKS[name](seconds=max(5.0, seconds / 6))
    if name == "gateway":
        return BENCHMARKS[name](steps=max(20, min(1000, round(seconds * 20))))
    return BENCHMARKS[name]()


def run(args) -> int:
    """Run the benchmarks; 1 if any one's conditions did not hold (its figures, if any, are printed
    with the reason, under ``condition_not_met``), else 0. Every benchmark's figures end with the
    machine's ``load_average`` (1, 5, 15 min) and ``cpu_count``, taken as it ends: the 1-minute
    average is the load during its last minute."""
    if args.seconds <= 0:
        raise ValueError("--seconds must be positive")
    names = args.only or list(BENCHMARKS)
    results = {}
    failed = interrupted = False
    with progress_bar("bench", total=len(names), quiet=args.json) as bar:
        try:
            for k, name in enumerate(names, start=1):
                bar.update(description=f"bench {name} ({k} of {len(names)})")
                try:
                    results[name] = {**_call(name, args.seconds), **machine_load()}
                except BenchmarkConditionNotMet as exc:
                    failed = True
                    results[name] = {**exc.figures, **machine_load(), "condition_not_met": str(exc)}
                    print(f"{name}: condition not met: {exc}", file=sys.stderr)
                if not args.json:
                    lines = [name] + [f"  {key:34s} {value}" for key, value in results[name].items()]
                    bar.print("\n".join(lines))
                bar.advance()
        except KeyboardInterrupt:
            interrupted = True
    if args.json:
        print(json.dumps({**results, "interrupted": True} if interrupted else results))
    if interrupted:
        return say_interrupted("bench", f"after {len(results)} of {len(names)} benchmarks")
    return 1 if failed else 0
