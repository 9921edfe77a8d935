"""``lbcb-om bench --only continuous``: the chapter-8 skew bridge as one continuous test.

The shipped example ``examples/hybrid/skew-bridge`` (pier 1 on the simulated
fifth-scale box, its axial force held at the scaled gravity load; piers 2-4
computed), the whole Rinaldi record (1990 steps of 10 ms), run continuously
(``backend/hybrid/continuous.py``) at a time scale of 10 on the realtime clock:
the 19.9 s record takes 199 s of test time, paced to the wall clock. Then the
same model ramp-hold on the virtual clock, for the deck's nRMS difference.

Figures: ``wall_s`` (the trajectory's wall time, from the first target),
``test_time_s`` (the box's clock over it), ``time_scale``, ``steps``,
``tracking_error_p95_m`` and ``max_tracking_error_m`` (|u^m − u^t| of a step at
the box), ``max_axial_error_ratio`` (|held − measured| / |held| of the axial
force at the worst step), ``energy_error_ratio`` (Mosqueda's energy error over the
input energy, at the end), ``delay_s`` and ``compensated_delay_s`` (the box's
delay and the lead that compensated it), ``overruns`` (ticks of the realtime clock
that came late), ``deck_nrms_vs_ramp_hold`` (deck x and y, over each one's peak).

The figures count only if the run was what they say (:func:`check_continuous`):
every step committed, on the realtime clock, a load held by the box, and fewer
than 5 % of its ticks late; otherwise :class:`BenchmarkConditionNotMet`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from backend.hybrid.bridge_bench import BRIDGE_MODEL
from backend.hybrid.continuous import ContinuousRun
from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.model_file import parse_model
from backend.hybrid.simulated_site import simulated_site_factory
from control_worker.benchmark_conditions import require

#: Late ticks of the realtime clock beyond which the figures are not of a paced run.
MAX_OVERRUN_FRACTION = 0.05


def _model(model_path: Path, steps: int | None, continuous: dict | None):
    data = json.loads(Path(model_path).read_text())
    if steps is not None:
        data["integrator"]["steps"] = steps
    data.pop("continuous", None)
    if continuous is not None:
        data["continuous"] = continuous
    return parse_model(data, base_dir=Path(model_path).resolve().parent, source=str(model_path))


def check_continuous(asked: int, completed: int, clock: str, held_loads: int, ticks: int, overruns: int,
                     figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``) unless every step asked was
    committed on the realtime clock, with a load held at a box, and at most
    :data:`MAX_OVERRUN_FRACTION` of the ``ticks`` were late."""
    require([f"{completed} of {asked} steps committed" if completed != asked else "",
             f"the clock was {clock!r}, not the realtime clock" if clock != "realtime" else "",
             "no box held a load (mixed-mode control)" if held_loads < 1 else "",
             f"{overruns} of {ticks} ticks came late" if overruns > MAX_OVERRUN_FRACTION * max(ticks, 1) else ""],
            "the continuous figures are not of the whole paced run", figures)


def continuous(steps: int | None = None, time_scale: float = 10.0, clock: str = "realtime",
               model_path: Path = BRIDGE_MODEL) -> dict:
    """Run the bridge continuously, then ramp-hold; the figures of the module docstring.

    Raises
    ------
    BenchmarkConditionNotMet
        :func:`check_continuous`.
    """
    model = _model(model_path, steps, {"time_scale": time_scale, "clock": clock})
    simulation = build_simulation(model, simulated_site_factory())
    try:
        trajectory = ContinuousRun(simulation, model.continuous)
        records = trajectory.run()
    finally:
        simulation.close()
    summary = trajectory.summary
    reference_model = _model(model_path, steps, None)
    reference = build_simulation(reference_model, simulated_site_factory())
    try:
        ramp_hold = run(reference)
    finally:
        reference.close()
    x = np.array([r.displacement[:2] for r in records])
    xr = np.array([r.displacement[:2] for r in ramp_hold[:len(records)]])
    nrms = {name: round(float(np.sqrt(np.mean((x[:, j] - xr[:, j]) ** 2)) / np.abs(xr[:, j]).max()), 5)
            for j, name in enumerate(("deck-x", "deck-y"))} if len(records) else {}
    figures = {"wall_s": round(summary.wall_s, 1), "test_time_s": round(summary.test_time_s, 1),
               "time_scale": time_scale, "clock": clock, "steps": summary.steps,
               "tracking_error_p95_m": float(f"{summary.tracking_error_p95_m():.4g}"),
               "max_tracking_error_m": float(f"{max(summary.tracking_errors_m, default=0.0):.4g}"),
               "max_axial_error_ratio": round(summary.max_load_error_ratio, 5),
               "energy_error_ratio": round(summary.energy_error_ratio, 5),
               "delay_s": {k: None if v is None else round(v, 4) for k, v in summary.delay_s.items()},
               "compensated_delay_s": {k: round(v, 4) for k, v in summary.compensated_delay_s.items()},
               "overruns": summary.overruns, "deck_nrms_vs_ramp_hold": nrms}
    held = sum(1 for sub in trajectory.experimental if sub.mapping.held_loads)
    ticks = round(summary.test_time_s / trajectory.period_s)
    check_continuous(model.total_steps(), summary.steps, clock, held, ticks, summary.overruns, figures)
    return figures
