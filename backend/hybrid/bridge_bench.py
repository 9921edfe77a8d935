"""``lbcb-om bench --only bridge``: the chapter-8 skew bridge on a virtual clock.

The shipped example ``examples/hybrid/skew-bridge`` (report §8.2-8.3): pier 1
on the simulated fifth-scale box under mixed-mode control, its axial force held
at the scaled gravity load (§8.3.3), piers 2-4 computed, the whole Rinaldi
record (1990 steps of 10 ms). Everything runs in this process: the box's plant
and controller tick on the virtual clock as fast as the machine allows, so the
wall time is the cost of the ticks the ramp-hold steps take plus the
coordinator's and the numerical piers' arithmetic.

Figures: ``wall_s``, ``cpu_s`` (this process's CPU time: what the wall time
would be on an idle core), ``steps``, ``steps_per_s`` (per wall second);
``mean_iterations`` and ``max_iterations`` (load iterations per step after the
directional ramp, Eq. 5.18); ``max_axial_error_ratio`` (the largest |held
load − measured load| / |held load| at any step: the report held ±20 N on
4500 N, 0.44 %);
``box_time_s`` (virtual seconds the box ran); ``peak_stroke_ratio`` and
``peak_stroke_mm`` (the largest |actuator stroke| over its half range, from
the measured poses); ``max_stroke_increment_mm`` (the largest change of an
actuator's stroke from one step to the next: what one ramp moves);
``peak_deck_mm`` (the deck's largest |x| and |y|).

The figures are of the whole run on the box only if it was (:func:`check_bridge`):
every step asked was committed, and an experimental substructure with held loads
(mixed-mode control) ran on its simulated box; otherwise
:class:`BenchmarkConditionNotMet` is raised with the reason and the figures.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.experimental import ExperimentalSubstructure
from backend.hybrid.model_file import ExperimentalSubstructureModel, HybridModel, parse_model
from backend.hybrid.simulated_site import simulated_site_factory
from control_worker.benchmark_conditions import require
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.simulation.config import SimulatedBoxConfig

#: The shipped example the benchmark runs.
BRIDGE_MODEL = Path(__file__).resolve().parents[2] / "examples" / "hybrid" / "skew-bridge" / "model.json"


def load_bridge(model_path: Path = BRIDGE_MODEL, steps: int | None = None) -> HybridModel:
    """The model of a JSON model file, run for its first ``steps`` steps only if given.

    The file's own dict is edited, not a dump of the parsed model: a dump sets
    every default explicitly, and the simulated site reads a section's explicit
    fields as overrides (``mixed_mode`` would bring its 2 s directional ramps).
    """
    data = json.loads(Path(model_path).read_text())
    if steps is not None:
        data["integrator"]["steps"] = steps
    return parse_model(data, base_dir=Path(model_path).resolve().parent, source=str(model_path))


def check_bridge(asked: int, completed: int, mixed_mode_sites: int, box_time_s: float,
                 figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless all ``asked`` steps were
    completed and at least one experimental substructure holding loads (``mixed_mode_sites``) ran
    on a simulated box for some virtual time (``box_time_s``)."""
    require([f"{completed} of {asked} steps completed" if completed != asked else "",
             "no experimental substructure holds a load (mixed-mode control)" if mixed_mode_sites < 1 else "",
             f"the simulated box ran {box_time_s:g} s of virtual time" if not box_time_s > 0 else ""],
            "the bridge's figures are not of the whole run on the box", figures)


def bridge(steps: int | None = None, model_path: Path = BRIDGE_MODEL) -> dict:
    """Run the skew-bridge example against the simulated box; its figures.

    Parameters
    ----------
    steps : int, optional
        Run only the record's first ``steps`` steps (default: all of it).
    model_path : Path
        A JSON model file (default: the shipped example).

    Returns
    -------
    dict
        The figures of the module docstring.

    Raises
    ------
    BenchmarkConditionNotMet
        :func:`check_bridge`: steps missing, or no mixed-mode experimental pier on the box.
    """
    model = load_bridge(model_path, steps)
    asked = model.total_steps()
    simulation = build_simulation(model, simulated_site_factory())
    try:
        start, cpu_start = time.perf_counter(), time.process_time()
        records = run(simulation)
        wall_s, cpu_s = time.perf_counter() - start, time.process_time() - cpu_start
        experimental = [(sub, spec) for sub, spec in zip(simulation.substructures, model.substructures)
                        if isinstance(spec, ExperimentalSubstructureModel)]
        box_time_s = sum(_box_time_s(sub) for sub, _ in experimental)
    finally:
        simulation.close()
    iterations, axial, stroke_ratio, stroke_mm, increment_mm = [], 0.0, 0.0, 0.0, 0.0
    for sub, spec in experimental:
        held = sorted(sub.mapping.held_loads)
        kinematics = _kinematics(spec)
        limits = kinematics.geometry.stroke_limit_m
        last = np.zeros(6)
        for record in records:
            local = record.substructures[sub.name]
            iterations.append(local["iterations"])
            for dof in held:
                target = local["target"][dof]
                axial = max(axial, abs(local["loads"][dof] - target) / abs(target))
            strokes = kinematics.lengths(np.array(local["measured"])) - kinematics.l0
            stroke_ratio = max(stroke_ratio, float(np.max(np.abs(strokes) / limits)))
            stroke_mm = max(stroke_mm, float(np.max(np.abs(strokes))) * 1e3)
            increment_mm = max(increment_mm, float(np.max(np.abs(strokes - last))) * 1e3)
            last = strokes
    deck = np.abs(np.array([r.displacement for r in records]))
    peak = deck.max(axis=0) if len(records) else np.zeros(len(model.dofs))
    figures = {"wall_s": round(wall_s, 1), "cpu_s": round(cpu_s, 1), "steps": len(records),
            "steps_per_s": round(len(records) / wall_s, 1) if wall_s > 0 else 0.0,
            "mean_iterations": round(float(np.mean(iterations)), 3) if iterations else 0.0,
            "max_iterations": max(iterations, default=0),
            "max_axial_error_ratio": round(axial, 5),
            "box_time_s": round(box_time_s, 1),
            "peak_stroke_ratio": round(stroke_ratio, 4), "peak_stroke_mm": round(stroke_mm, 3),
            "max_stroke_increment_mm": round(increment_mm, 3),
            "peak_deck_mm": {name: round(float(v) * 1e3, 1) for name, v in zip(model.dofs, peak)
                             if name in ("deck-x", "deck-y")},
               "steps_asked": asked}
    check_bridge(asked, len(records), sum(1 for sub, _ in experimental if sub.mapping.held_loads),
                 box_time_s, figures)
    return figures


def _kinematics(spec: ExperimentalSubstructureModel) -> Kinematics:
    """The kinematics of the simulated box the substructure runs on (its control point)."""
    box = SimulatedBoxConfig(preset=spec.site.preset, specimen=spec.site.specimen)
    return Kinematics(preset(box.preset), box.attachment_point_m)


def _box_time_s(sub) -> float:
    """Virtual seconds the simulated box of ``sub`` has run (0 for other sites)."""
    runner = getattr(sub.site, "runner", None) if isinstance(sub, ExperimentalSubstructure) else None
    return float(runner.time_s) if runner is not None else 0.0
