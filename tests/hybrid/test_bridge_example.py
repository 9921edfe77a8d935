"""The chapter-8 skew bridge example and its benchmark.

``examples/hybrid/skew-bridge``: the three-span 30° skew bridge of report
§6.3-6.4 with pier 1 on the simulated fifth-scale box (axial force held,
§8.3.3) and piers 2-4 computed. The README's numbers are checked here (the
first frequency of Table 7.1, the held load as the scaled gravity load), and
the hybrid run is compared with the same bridge all numerical on the first
300 steps of the record (3 s, through the Rinaldi pulse): 1.1 s of wall time on
this machine when quiet, ~6 s under a load average of 10.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backend.hybrid.bridge_bench import BRIDGE_MODEL, bridge, load_bridge
from backend.hybrid.coordinator import build_simulation, run
from backend.hybrid.model_file import ExperimentalSubstructureModel, load_model, parse_model
from backend.hybrid.simulated_site import site_from_model, simulated_site_factory

STEPS = 300
G = 9.81


def _all_numerical(steps: int):
    """The example with the experimental pier replaced by the same numerical pier model."""
    data = json.loads(BRIDGE_MODEL.read_text())
    data["integrator"]["steps"] = steps
    for i, sub in enumerate(data["substructures"]):
        if sub["kind"] == "experimental":
            data["substructures"][i] = {"name": sub["name"], "kind": "numerical", "dofs": sub["dofs"],
                                        "mapping": sub["mapping"], "specimen": sub["site"]["specimen"]}
    return parse_model(data, base_dir=BRIDGE_MODEL.parent)


def _frequencies_hz(model) -> np.ndarray:
    simulation = build_simulation(model)
    try:
        w2 = np.linalg.eigvals(np.linalg.solve(model.mass_matrix(), simulation.initial_stiffness)).real
    finally:
        simulation.close()
    return np.sqrt(np.sort(w2)) / (2 * math.pi)


def test_the_example_is_one_experimental_pier_and_three_numerical_ones():
    model = load_model(BRIDGE_MODEL)
    kinds = {sub.name: sub.kind for sub in model.substructures}
    assert kinds == {"pier1": "experimental", "pier2": "numerical", "pier3": "numerical",
                     "pier4": "numerical"}
    experimental = model.substructures[0]
    assert isinstance(experimental, ExperimentalSubstructureModel)
    assert experimental.site.preset.startswith("fifth-scale")
    assert experimental.site.specimen.kind == "rc-pier"
    mappings = [sub.to_mapping() for sub in model.substructures]
    assert all(m.held_loads == {2: mappings[0].held_loads[2]} for m in mappings)   # z held, all alike
    assert all(sub.specimen.kind == "rc-pier" for sub in model.substructures[1:])


def test_the_first_frequency_is_table_7_1s_and_the_held_load_is_the_scaled_gravity_load():
    model = _all_numerical(10)
    frequencies = _frequencies_hz(model)
    assert frequencies[0] == pytest.approx(1.97, rel=0.005)      # longitudinal, skew 30°, fibre model
    assert frequencies[1] > frequencies[0]                       # transverse next (README: why higher)
    # four piers carry the bents' tributary deck weight (half of each span next to a bent)
    mapping = model.substructures[0].to_mapping()
    deck_mass_kg = model.mass_matrix()[0, 0]
    side_m, middle_m = 30.48, 36.58
    bents_share = (side_m + middle_m) / (2 * side_m + middle_m)
    carried_n = 4 * mapping.held_loads[2] * mapping.force_scale
    assert carried_n == pytest.approx(deck_mass_kg * G * bents_share, rel=1e-4)
    # stiffness similitude: s_f·s_d = 20, Table B.1's length scale
    assert mapping.force_scale * mapping.displacement_scale == pytest.approx(20.0, rel=1e-4)


def test_the_saved_model_runs_the_same_ramps():
    """A run saves ``model_dump(mode="json")`` and parses it again (backend, ``--steps``):
    the experimental pier's site must get the same ramp-hold and mixed-mode settings."""
    model = load_model(BRIDGE_MODEL)
    saved = parse_model(model.model_dump(mode="json"))
    sites = [site_from_model(m.substructures[0].site, m.substructures[0]) for m in (model, saved)]
    try:
        assert sites[0].controller.settings == sites[1].controller.settings
        assert sites[0].controller.settings.directional.ramp_time_s == 0.05
    finally:
        for site in sites:
            site.close()


def test_the_experimental_pier_gives_the_all_numerical_result_within_the_control_error():
    hybrid = build_simulation(load_bridge(steps=STEPS), simulated_site_factory())
    try:
        records = run(hybrid)
    finally:
        hybrid.close()
    reference = run(build_simulation(_all_numerical(STEPS)))
    assert len(records) == len(reference) == STEPS

    mapping = load_model(BRIDGE_MODEL).substructures[0].to_mapping()
    pier = [r.substructures["pier1"] for r in records]
    assert all(p["converged"] for p in pier)
    held = mapping.held_loads[2]
    axial_error_n = np.array([abs(p["loads"][2] - held) for p in pier])
    assert axial_error_n.max() <= 0.005 * held                   # the report: ±20 N on 4500 N
    # the box's displacement control error, at prototype scale (m)
    target = np.array([p["target"] for p in pier])
    measured = np.array([p["measured"] for p in pier])
    control_error_m = np.abs(target - measured)[:, :2].max() / mapping.displacement_scale

    deck = slice(0, 2)                                           # deck-x, deck-y
    got = np.array([r.displacement for r in records])[:, deck]
    want = np.array([r.displacement for r in reference])[:, deck]
    assert np.abs(want).max() > 50 * control_error_m             # the record's pulse is in the window
    assert np.abs(got - want).max() <= 2 * control_error_m
    assert np.abs(got).max(axis=0) == pytest.approx(np.abs(want).max(axis=0), rel=0.01)


def test_the_bridge_benchmark_reports_its_figures():
    figures = bridge(steps=20)
    assert figures["steps"] == 20
    for key in ("wall_s", "steps_per_s", "mean_iterations", "max_axial_error_ratio"):
        assert figures[key] >= 0
    assert figures["max_axial_error_ratio"] <= 0.005
    assert 0 < figures["peak_stroke_ratio"] < 1
    assert figures["box_time_s"] > 0
