"""``lbcb-om demo``: run a named scenario on the simulated box and report each step."""

from __future__ import annotations

import json
import math
import sys

from control_worker.geometry import DOF_NAMES
from control_worker.scenarios import SCENARIOS, iter_scenario, scenario

_LOAD_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run a ramp-hold scenario on the simulated box",
        description="Run a named scenario on the simulated box and report every step. "
                    "Scenarios: " + "; ".join(f"{s.name}: {s.description}" for s in SCENARIOS.values()))
    parser.add_argument("--scenario", default="aluminum-lateral", choices=sorted(SCENARIOS),
                        help="scenario to run (default: aluminum-lateral)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON document (SI units)")
    parser.set_defaults(run=run)


def _display(dof: int, value: float) -> str:
    """mm for translations, degrees for rotations."""
    return f"{value * 1e3:10.4f}" if dof < 3 else f"{math.degrees(value):10.5f}"


def _load(dof: int, value: float) -> str:
    return f"{_LOAD_NAMES[dof]} {value / 1e3:8.4f} {'kN' if dof < 3 else 'kN·m'}"


def _print_step(result) -> None:
    state = "yes" if result.converged else "NO"
    print(f"\nstep {result.step:3d}   converged {state}   integrator updates {result.iterations}   "
          f"convergence {result.convergence_time_s:.2f} s   step time {result.duration_s:.2f} s")
    print(f"  {'dof':8s}{'target':>10s}{'measured':>10s}{'error':>10s}    load")
    for j, name in enumerate(DOF_NAMES):
        unit = "[mm]" if j < 3 else "[deg]"
        print(f"  {name:3s}{unit:5s}{_display(j, result.target[j])}{_display(j, result.measured[j])}"
              f"{_display(j, result.error[j])}    {_load(j, result.loads[j])}")
    sys.stdout.flush()


def run(args) -> int:
    chosen = scenario(args.scenario)
    if args.json:
        steps = [r.to_dict() for r in iter_scenario(chosen.name, args.seed)]
        print(json.dumps({"scenario": chosen.name, "description": chosen.description,
                          "specimen": chosen.specimen.kind, "units": "SI (m, rad, N, N·m, s)",
                          "steps": steps}))
        return 0
    print(f"scenario {chosen.name}: {chosen.description}")
    print(f"ramp {chosen.settings.ramp_time_s:g} s, hold {chosen.settings.hold_time_s:g} s, "
          f"digital integrator {'on' if chosen.settings.integrator else 'off'}, "
          f"{len(chosen.targets)} steps on the simulated 1/5th-scale box")
    converged = 0
    for result in iter_scenario(chosen.name, args.seed):
        _print_step(result)
        converged += result.converged
    print(f"\n{converged} of {len(chosen.targets)} steps within stroke tolerance before the hold")
    return 0
