"""``lbcb-om demo``: run a named scenario on the simulated box and report each step
(or, for a procedure such as ``attach-and-balance``, its figures)."""

from __future__ import annotations

import json
import math
import sys

from control_worker.geometry import DOF_NAMES
from control_worker.scenarios import PROCEDURES, SCENARIOS, iter_scenario, scenario

UNITS = "SI (m, rad, N, N·m, s)"
LOAD_NAMES = ("Fx", "Fy", "Fz", "Mx", "My", "Mz")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="run a ramp-hold scenario on the simulated box",
        description="Run a named scenario on the simulated box and report every step. "
                    "Scenarios: " + "; ".join(f"{s.name}: {s.description}"
                                              for s in (*SCENARIOS.values(), *PROCEDURES.values())))
    parser.add_argument("--scenario", default="aluminum-lateral", choices=sorted((*SCENARIOS, *PROCEDURES)),
                        help="scenario to run (default: aluminum-lateral)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON document (SI units)")
    parser.set_defaults(run=run)


def _quantity(dof: int, value: float, load: bool) -> str:
    """mm / deg for displacements, kN / kN·m for loads."""
    if load:
        return f"{value / 1e3:10.4f} {'kN  ' if dof < 3 else 'kN·m'}"
    return f"{value * 1e3:10.4f} mm  " if dof < 3 else f"{math.degrees(value):10.5f} deg "


def _print_step(result) -> None:
    load_axes = set(getattr(result, "load_axes", ()))
    state = "yes" if result.converged else "NO"
    if load_axes:
        header = (f"load iterations {result.iterations}   Broyden updates "
                  f"{result.broyden_updates}   ramps {len(result.ramps)}")
    else:
        header = (f"integrator updates {result.iterations}   convergence "
                  f"{result.convergence_time_s:.2f} s   step time {result.duration_s:.2f} s")
    print(f"\nstep {result.step:3d}   converged {state}   {header}")
    print(f"  {'dof':4s}{'mode':6s}{'target':>16s}{'displacement':>16s}{'load':>16s}{'error':>16s}")
    for j, name in enumerate(DOF_NAMES):
        load = j in load_axes
        print(f"  {name:4s}{'load' if load else 'disp':6s}{_quantity(j, result.target[j], load)}"
              f"{_quantity(j, result.measured[j], False)}{_quantity(j, result.loads[j], True)}"
              f"{_quantity(j, result.error[j], load)}")
    sys.stdout.flush()


def _six(names, values, load: bool) -> str:
    """Six labelled quantities on one line (mm / deg or kN / kN·m)."""
    return " ".join(f"{name} {_quantity(j, v, load).strip()}" for j, (name, v) in enumerate(zip(names, values)))


def _run_procedure(args) -> int:
    chosen = PROCEDURES[args.scenario]
    figures = chosen.run(args.seed)
    if args.json:
        print(json.dumps({"scenario": chosen.name, "description": chosen.description,
                          "specimen": chosen.specimen.kind, "units": UNITS, **figures}))
        return 0
    print(f"scenario {chosen.name}: {chosen.description}")
    event = figures["attach_event"]
    print(f"specimen attached at t = {event['time_s']:.3f} s at the true pose "
          + _six(DOF_NAMES, event["pose"], load=False))
    print("had its zero been the nominal pose it would carry "
          + _six(LOAD_NAMES, figures["nominal_zero_loads"], load=True))
    print(f"largest load-cell reading after attaching, pressure off: "
          f"{figures['max_force_reading_before_pressure_n']:.1f} N")
    print(f"pressure on (low, then high) after auto-balance: platform moved at most "
          f"{figures['max_motion_at_pressure_on_m'] * 1e3:.4f} mm and "
          f"{math.degrees(figures['max_rotation_at_pressure_on_rad']):.5f} deg; "
          f"actuator forces changed at most {figures['max_force_change_at_pressure_on_n']:.1f} N")
    return 0


def run(args) -> int:
    if args.scenario in PROCEDURES:
        return _run_procedure(args)
    chosen = scenario(args.scenario)
    if args.json:
        steps = [r.to_dict() for r in iter_scenario(chosen.name, args.seed)]
        print(json.dumps({"scenario": chosen.name, "description": chosen.description,
                          "specimen": chosen.specimen.kind, "units": UNITS, "steps": steps}))
        return 0
    print(f"scenario {chosen.name}: {chosen.description}")
    if chosen.load_axes:
        d, i = chosen.mixed.directional, chosen.mixed.iterative
        print(f"load control on {', '.join(sorted(chosen.load_axes))}: directional ramp "
              f"{d.ramp_time_s:g} s / hold {d.hold_time_s:g} s, iterative ramps {i.ramp_time_s:g} s / "
              f"{i.hold_time_s:g} s, Broyden-updated stiffness Jacobian (report §5.3)")
    else:
        print(f"ramp {chosen.settings.ramp_time_s:g} s, hold {chosen.settings.hold_time_s:g} s, "
              f"digital integrator {'on' if chosen.settings.integrator else 'off'}")
    print(f"{len(chosen.targets)} steps on the simulated 1/5th-scale box")
    converged = 0
    for result in iter_scenario(chosen.name, args.seed):
        _print_step(result)
        converged += result.converged
    what = "load" if chosen.load_axes else "stroke"
    print(f"\n{converged} of {len(chosen.targets)} steps converged within {what} tolerance")
    return 0
