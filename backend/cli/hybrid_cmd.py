"""``lbcb-om hybrid``: run a hybrid simulation from a model file, validate one, print the schema.

``run`` drives the model's experimental substructures on in-process simulated
boxes (no server), ramp-hold at every step on a virtual clock (the plant runs as
fast as the machine allows), or as one continuous trajectory (``--continuous``
or the model's ``continuous`` section) on the virtual or the realtime clock. The
model file format is ``docs/hybrid.md``.

On a terminal (not ``--json``) a bar on stderr shows the steps committed and the
model time. Ctrl-C stops the run: every box holds where it is, the summary of
the steps done is printed marked interrupted (with how far each simulated box
moved while it held), and the command exits 130.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.cli.progress import ProgressBar, progress_bar, say_interrupted
from backend.gateway.remote_box import RemoteRefused
from backend.hybrid.continuous import ContinuousRun
from backend.hybrid.coordinator import HybridSimulation, HybridStepFailed, build_simulation
from backend.hybrid.experimental import ExperimentalSubstructure
from backend.hybrid.model_file import HybridModel, load_model, parse_model
from backend.hybrid.simulated_site import simulated_site_factory

#: A bad model file or command line exits 2 (``backend.cli.main``), nothing run.
#: Exit code of a run a substructure stopped (the steps before it are reported).
STEP_FAILED = 1


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "hybrid", help="hybrid simulation: run a model file, validate it, print the schema",
        description=__doc__.split("\n\n")[1].replace("\n", " "))
    sub = parser.add_subparsers(dest="hybrid_command", required=True)
    run_parser = sub.add_parser("run", help="run a model file on simulated sites (virtual clock)")
    run_parser.add_argument("file", type=Path, help="model file (.json or .toml)")
    run_parser.add_argument("--json", action="store_true",
                            help="print one JSON object: steps, dt, dofs, displacement (m), summary")
    run_parser.add_argument("--steps", type=_positive_int, metavar="N",
                            help="run only the first N steps of the record")
    mode = run_parser.add_mutually_exclusive_group()
    mode.add_argument("--continuous", action="store_true",
                      help="one continuous trajectory (the model's continuous section, or its defaults)")
    mode.add_argument("--ramp-hold", action="store_true",
                      help="ramp-hold at every step even if the model has a continuous section")
    run_parser.add_argument("--time-scale", type=float, metavar="X",
                            help="continuous: test time / model time, 1 (real time) to 100")
    run_parser.add_argument("--clock", choices=("virtual", "realtime"),
                            help="continuous: as fast as the machine allows, or paced to the wall clock")
    run_parser.add_argument("--no-delay-compensation", action="store_true",
                            help="continuous: command the path itself, not ahead of it by the box's delay")
    run_parser.set_defaults(run=_run)
    validate_parser = sub.add_parser("validate", help="check a model file and say what it holds")
    validate_parser.add_argument("file", type=Path, help="model file (.json or .toml)")
    validate_parser.set_defaults(run=_validate)
    schema_parser = sub.add_parser("schema", help="print the model file's JSON schema")
    schema_parser.set_defaults(run=_schema)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"a whole number of steps ≥ 1, not {text!r}")
    return value


def _one_line(error: Exception) -> str:
    """A model file's problems on one line: the heading, then each problem after a '; '."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()] or [type(error).__name__]
    return " ".join([lines[0], "; ".join(lines[1:])]).strip()


def _load(path: Path) -> HybridModel:
    try:
        return load_model(path)
    except ValueError as error:
        raise ValueError(_one_line(error)) from None


def _schema(args) -> int:
    print(json.dumps(HybridModel.model_json_schema(), indent=2))
    return 0


def _validate(args) -> int:
    model = _load(args.file)
    kinds = ", ".join(f"{s.name} ({s.kind})" for s in model.substructures) or "none"
    print(f"{args.file}: valid: {model.name!r}, {len(model.dofs)} DOFs, {model.total_steps()} steps of "
          f"{model.integrator.dt_s:g} s, alpha {model.integrator.alpha:g}, substructures: {kinds}")
    return 0


def _with_steps(model: HybridModel, steps: int | None, path: Path) -> HybridModel:
    """The model with ``integrator.steps`` set, validated again (steps within the record)."""
    if steps is None:
        return model
    data = model.model_dump(mode="json")
    data["integrator"]["steps"] = steps
    try:
        return parse_model(data, source=str(path))
    except ValueError as error:
        raise ValueError(_one_line(error)) from None


def _with_mode(model: HybridModel, args, path: Path) -> HybridModel:
    """The model in the mode the command line asks: ``--ramp-hold`` drops its continuous section,
    ``--continuous`` adds one (the defaults) if it has none, and ``--time-scale``, ``--clock`` and
    ``--no-delay-compensation`` change it (refused on a ramp-hold run); validated again."""
    continuous_options = [name for name, given in (("--time-scale", args.time_scale is not None),
                                                   ("--clock", args.clock is not None),
                                                   ("--no-delay-compensation", args.no_delay_compensation))
                          if given]
    data = model.model_dump(mode="json", exclude_unset=True)
    if args.ramp_hold:
        data.pop("continuous", None)
    elif args.continuous and data.get("continuous") is None:
        data["continuous"] = {}
    if continuous_options and data.get("continuous") is None:
        raise ValueError(f"{', '.join(continuous_options)}: only for a continuous run (--continuous, or a model "
                         "with a continuous section)")
    section = data.get("continuous")
    if section is not None:
        if args.time_scale is not None:
            section["time_scale"] = args.time_scale
        if args.clock is not None:
            section["clock"] = args.clock
        if args.no_delay_compensation:
            section["trajectory"] = {**(section.get("trajectory") or {}), "delay_compensation": False}
    try:
        return parse_model(data, source=str(path))
    except ValueError as error:
        raise ValueError(_one_line(error)) from None


def _run(args) -> int:
    model = _with_mode(_with_steps(_load(args.file), args.steps, args.file), args, args.file)
    with progress_bar(model.name, total=model.total_steps(), quiet=args.json) as bar:
        try:
            run = _simulate(model, args.file, bar)
        except KeyboardInterrupt:             # while the model was built: nothing to report
            run = None
    if run is None:
        return say_interrupted("hybrid", "before the first step")
    records, simulation = run.records, run.simulation
    if args.json:
        document = {"name": model.name, "steps": len(records), "dt": simulation.dt_s,
                    "dofs": list(simulation.dofs),
                    "displacement": [list(map(float, r.displacement)) for r in records],
                    "summary": run.summary, "error": run.failure, "model": model.model_dump(mode="json")}
        if run.interrupted:
            document.update(interrupted=True, held=run.held)
        print(json.dumps(document, allow_nan=False))
    else:
        _print_summary(model.name, run.summary)
        if run.interrupted:
            _print_held(len(records), simulation.total_steps, run.held)
    if run.interrupted:
        boxes = "; the box holds" if len(run.held) == 1 else "; every box holds" if run.held else ""
        return say_interrupted("hybrid", f"after {len(records)} of {simulation.total_steps} steps{boxes}")
    if run.failure is not None:
        print(f"lbcb-om hybrid: step {len(records) + 1} failed: {run.failure}", file=sys.stderr)
        return STEP_FAILED
    return 0


@dataclass
class _Run:
    """What a run did: its committed steps, and how it ended.

    Attributes
    ----------
    failure : str or None
        Why a substructure stopped it.
    interrupted : bool
        Ctrl-C during the steps: every site was closed, so every box holds.
    held : dict
        Then: :meth:`SimulatedSite.held_motion` of each simulated box, by substructure.
    """

    simulation: HybridSimulation
    records: list
    summary: dict
    failure: str | None = None
    interrupted: bool = False
    held: dict = field(default_factory=dict)


def _simulate(model: HybridModel, path: Path, bar: ProgressBar) -> _Run:
    """Build and run ``model``, each committed step advancing ``bar``; a Ctrl-C while
    the model is built goes on up (the sites built so far closed)."""
    try:
        simulation = build_simulation(model, simulated_site_factory())
    except (ValueError, RemoteRefused) as error:     # e.g. a remote site that cannot be reached
        raise ValueError(f"{path}: {_one_line(error)}") from None
    continuous = None
    if model.continuous is not None:
        try:
            continuous = ContinuousRun(simulation, model.continuous)
        except ValueError as error:
            simulation.close()
            raise ValueError(f"{path}: {_one_line(error)}") from None
        except KeyboardInterrupt:
            simulation.close()
            raise
    records, failure, interrupted = [], None, False
    start = time.perf_counter()

    def show(record) -> None:
        records.append(record)
        bar.update(len(records), description=f"{model.name}  t {record.time_s:.2f} s")

    try:
        if continuous is not None:
            continuous.run(on_step=show)
        else:
            while not simulation.done:
                show(simulation.step())
    except HybridStepFailed as error:
        failure = str(error)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        simulation.close()
    wall_s = time.perf_counter() - start
    experimental = [sub for sub in simulation.substructures if isinstance(sub, ExperimentalSubstructure)]
    held = ({sub.name: sub.site.held_motion() for sub in experimental if hasattr(sub.site, "held_motion")}
            if interrupted else {})
    summary = summarise(records, simulation.dofs, [sub.name for sub in experimental], wall_s)
    summary["continuous"] = None if continuous is None else continuous.summary.to_dict()
    return _Run(simulation, records, summary, failure, interrupted, held)


def summarise(records, dofs: list[str], experimental: list[str], wall_s: float) -> dict:
    """Peaks per DOF, the experimental substructures' load iterations, the speed.

    Parameters
    ----------
    records : list of StepRecord
    dofs : list of str
        The global DOF names.
    experimental : list of str
        Names of the experimental substructures.
    wall_s : float
        Wall time of the steps, s.

    Returns
    -------
    dict
        ``peak_displacement_m`` and ``peak_restoring_force_n`` by DOF name,
        ``mean_iterations`` and ``max_iterations`` over every experimental step
        (None without experimental substructures), ``wall_s``, ``steps_per_s``.
    """
    displacement = np.array([r.displacement for r in records]).reshape(len(records), len(dofs))
    force = np.array([r.restoring_force for r in records]).reshape(len(records), len(dofs))
    iterations = [r.substructures[name]["iterations"] for r in records for name in experimental]
    return {
        "peak_displacement_m": dict(zip(dofs, np.abs(displacement).max(axis=0, initial=0.0).tolist())),
        "peak_restoring_force_n": dict(zip(dofs, np.abs(force).max(axis=0, initial=0.0).tolist())),
        "mean_iterations": float(np.mean(iterations)) if iterations else None,
        "max_iterations": int(max(iterations)) if iterations else None,
        "wall_s": wall_s,
        "steps_per_s": len(records) / wall_s if wall_s > 0 else None,
    }


def _print_summary(name: str, summary: dict) -> None:
    """The peaks in mm and kN (mrad and kN·m on rotational DOFs), the iterations, the speed."""
    print(f"hybrid run {name}")
    print(f"  {'dof':16s}{'peak displacement':>20s}{'peak restoring force':>24s}")
    print(f"  {'':16s}{'mm (mrad)':>20s}{'kN (kN·m)':>24s}")
    for dof, peak in summary["peak_displacement_m"].items():
        print(f"  {dof:16s}{peak * 1e3:20.3f}{summary['peak_restoring_force_n'][dof] / 1e3:24.3f}")
    if summary["mean_iterations"] is not None:
        print(f"  load iterations per experimental step: mean {summary['mean_iterations']:.2f}, "
              f"max {summary['max_iterations']}")
    continuous = summary.get("continuous")
    if continuous is not None:
        print(f"  continuous: {continuous['test_time_s']:.1f} s of test time; tracking error p95 "
              f"{continuous['tracking_error_p95_m'] * 1e3:.4f} mm, max {continuous['max_tracking_error_m'] * 1e3:.4f} mm; "
              f"held load error max {continuous['max_load_error_ratio']:.3%}; energy error "
              f"{continuous['energy_error_ratio']:.3%} of the input")
        for name, delay in continuous["delay_s"].items():
            lead = continuous["compensated_delay_s"][name]
            measured = "not measured" if delay is None else f"{delay * 1e3:.1f} ms"
            print(f"  {name}: the box's delay {measured}, compensated {lead * 1e3:.1f} ms")
        if continuous["late_ticks"] or continuous["overruns"]:
            print(f"  {continuous['late_ticks']} ticks slowed waiting for a target, "
                  f"{continuous['overruns']} late ticks of the clock")
    rate = summary["steps_per_s"]
    print(f"  wall time {summary['wall_s']:.1f} s" + (f" ({rate:.0f} steps/s)" if rate else ""))


def _print_held(done: int, total: int, held: dict) -> None:
    """The interrupted run's last lines: how far it got, how far each box moved while it held."""
    print(f"  interrupted after {done} of {total} steps")
    for name, motion in held.items():
        print(f"  {name}: {motion['phase']}, moved {motion['moved_m'] * 1e3:.4f} mm and "
              f"{motion['moved_rad'] * 1e3:.4f} mrad in the {motion['held_s']:g} s after, "
              f"{motion['final_moved_m'] * 1e6:.3f} µm in its last {motion['final_s']:g} s")
