"""``lbcb-om bench``: run named benchmarks and print their figures."""

from __future__ import annotations

import json

from control_worker.benchmarks import BENCHMARKS


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("bench", help="run benchmarks and print figures",
                                   description="Benchmarks: " + ", ".join(BENCHMARKS))
    parser.add_argument("--only", nargs="+", choices=sorted(BENCHMARKS), metavar="NAME",
                        help=f"run only these ({', '.join(BENCHMARKS)})")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="duration of the real-time loop benchmark (default 60)")
    parser.set_defaults(run=run)


def run(args) -> int:
    names = args.only or list(BENCHMARKS)
    results = {}
    for name in names:
        results[name] = BENCHMARKS[name](seconds=args.seconds) if name == "loop" else BENCHMARKS[name]()
        if not args.json:
            print(name)
            for key, value in results[name].items():
                print(f"  {key:28s} {value}")
    if args.json:
        print(json.dumps(results))
    return 0
