"""``lbcb-om``: the command-line entry point.

Each sub-command lives in its own module with ``add_parser(subparsers)`` and
``run(args) -> int``; this module only dispatches.
"""

from __future__ import annotations

import argparse
import sys

from backend.cli import bench_cmd, calibrate_cmd, db_cmd, demo_cmd, export_cmd, hybrid_cmd, kinematics_cmd, serve_cmd

_COMMANDS = (serve_cmd, kinematics_cmd, demo_cmd, calibrate_cmd, bench_cmd, hybrid_cmd, db_cmd, export_cmd)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="lbcb-om", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for module in _COMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, RuntimeError) as exc:
        print(f"lbcb-om {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
