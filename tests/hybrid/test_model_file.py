"""The hybrid model file: JSON or TOML, validated, paths relative to the file, saved
JSON-safe with absolute paths; bad files refused with a message naming the problem."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from backend.hybrid.model_file import HybridModel, ModelFileError, load_model, parse_model

RECORDS = Path(__file__).resolve().parents[2] / "examples/ground-motions"
EL_CENTRO = "ImperialValley1940_ElCentroArray9_180.AT2"

TWO_PIERS = {
    "name": "two piers",
    "description": "a deck on two numerical RC piers, one of them with its axial force held",
    "dofs": ["deck-x", "deck-y"],
    "mass": [2.0e5, 2.0e5],
    "stiffness": [[0.0, 0.0], [0.0, 0.0]],
    "damping": {"rayleigh": {"ratios": [0.05, 0.05], "modes": [1, 2]}},
    "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": 200},
    "ground_motion": {"components": [
        {"file": EL_CENTRO, "format": "at2", "scale": 1.5, "direction": [1.0, 0.0], "baseline_correction": True},
    ]},
    "substructures": [
        {"name": "pier-1", "kind": "numerical", "dofs": ["deck-x", "deck-y"],
         "mapping": {"transform": {"x": [1.0, 0.0], "y": [0.0, 1.0]}, "displacement_scale": 0.2,
                     "force_scale": 25.0, "held_loads": {"z": 4448.0}},
         "specimen": {"kind": "rc-pier", "params": {}}},
        {"name": "pier-2", "kind": "experimental", "dofs": ["deck-x"],
         "mapping": {"transform": {"x": [1.0]}, "displacement_scale": 0.2, "force_scale": 25.0},
         "site": {"kind": "simulated", "preset": "fifth-scale-left",
                  "specimen": {"kind": "rc-pier", "params": {}}}},
    ],
}


@pytest.fixture
def folder(tmp_path):
    shutil.copy(RECORDS / EL_CENTRO, tmp_path / EL_CENTRO)
    return tmp_path


def write_json(folder, spec, name="model.json"):
    path = folder / name
    path.write_text(json.dumps(spec))
    return path


def test_json_model_loads_with_paths_relative_to_its_folder(folder, monkeypatch):
    monkeypatch.chdir("/")
    model = load_model(write_json(folder, TWO_PIERS))
    assert model.ground_motion.components[0].file == (folder / EL_CENTRO).resolve()
    np.testing.assert_array_equal(model.mass_matrix(), np.diag([2.0e5, 2.0e5]))
    assert model.total_steps() == 200
    assert model.dof_indices(["deck-y"]) == [1]
    mapping = model.substructures[0].to_mapping()
    assert mapping.held_loads == {2: 4448.0} and mapping.transform.shape == (6, 2)


def test_saved_model_is_json_safe_absolute_and_reloads_the_same(folder):
    model = load_model(write_json(folder, TWO_PIERS))
    saved = json.loads(json.dumps(model.model_dump(mode="json")))
    assert Path(saved["ground_motion"]["components"][0]["file"]).is_absolute()
    assert parse_model(saved, base_dir=Path("/nowhere")) == model


def test_a_saved_model_keeps_its_control_overrides_overrides(folder):
    """A section that sets one field must not come back from a save setting them all (the
    controller's 2 s default ramps over the simulated site's fast hybrid ones)."""
    from backend.hybrid.simulated_site import site_from_model

    spec = copy.deepcopy(TWO_PIERS)
    spec["substructures"][1]["mixed_mode"] = {"max_iterations": 7}
    spec["substructures"][1]["ramp_hold"] = {"hold_time_s": 0.02}
    model = load_model(write_json(folder, spec))
    saved = json.loads(json.dumps(model.model_dump(mode="json")))
    assert saved["substructures"][1]["mixed_mode"] == {"max_iterations": 7}
    again = parse_model(saved)
    for substructure in (model.substructures[1], again.substructures[1]):
        site = site_from_model(substructure.site, substructure)
        mixed, ramp_hold = site.controller.settings, site.runner.settings
        site.close()
        assert mixed.max_iterations == 7
        assert mixed.directional.ramp_time_s == ramp_hold.ramp_time_s < 1.0
        assert ramp_hold.hold_time_s == 0.02


def test_toml_model_is_the_same_model(folder):
    toml = f"""
name = "two piers"
description = "a deck on two numerical RC piers, one of them with its axial force held"
dofs = ["deck-x", "deck-y"]
mass = [2.0e5, 2.0e5]
stiffness = [[0.0, 0.0], [0.0, 0.0]]
damping = {{ rayleigh = {{ ratios = [0.05, 0.05], modes = [1, 2] }} }}
integrator = {{ dt_s = 0.01, alpha = -0.1, steps = 200 }}

[[ground_motion.components]]
file = "{EL_CENTRO}"
format = "at2"
scale = 1.5
direction = [1.0, 0.0]
baseline_correction = true

[[substructures]]
name = "pier-1"
kind = "numerical"
dofs = ["deck-x", "deck-y"]
specimen = {{ kind = "rc-pier", params = {{}} }}

[substructures.mapping]
transform = {{ x = [1.0, 0.0], y = [0.0, 1.0] }}
displacement_scale = 0.2
force_scale = 25.0
held_loads = {{ z = 4448.0 }}

[[substructures]]
name = "pier-2"
kind = "experimental"
dofs = ["deck-x"]
mapping = {{ transform = {{ x = [1.0] }}, displacement_scale = 0.2, force_scale = 25.0 }}
site = {{ kind = "simulated", preset = "fifth-scale-left", specimen = {{ kind = "rc-pier", params = {{}} }} }}
"""
    path = folder / "model.toml"
    path.write_text(toml)
    assert load_model(path) == load_model(write_json(folder, TWO_PIERS))


def test_the_schema_documents_every_section():
    schema = HybridModel.model_json_schema()
    assert {"name", "dofs", "mass", "stiffness", "damping", "integrator", "ground_motion",
            "substructures"} <= set(schema["properties"])
    assert schema["additionalProperties"] is False
    assert "alpha" in schema["$defs"]["IntegratorModel"]["properties"]


def broken(change):
    spec = copy.deepcopy(TWO_PIERS)
    change(spec)
    return spec


BAD = {
    "unknown top-level key": (lambda s: s.update(masses=[1.0]), r"masses: unknown key"),
    "unknown nested key": (lambda s: s["integrator"].update(gamma=0.6), r"integrator.gamma: unknown key"),
    "mass of the wrong size": (lambda s: s.update(mass=[1.0, 2.0, 3.0]), r"mass must be 2 values"),
    "stiffness of the wrong size": (lambda s: s.update(stiffness=[[1.0, 0.0]]), r"stiffness must be 2×2"),
    "damping of the wrong size": (lambda s: s.update(damping=[[1.0]]), r"damping must be 2×2"),
    "alpha above 0": (lambda s: s["integrator"].update(alpha=0.1),
                      r"integrator.alpha: alpha must be in \[-1/3, 0\] .*got 0.1"),
    "alpha below -1/3": (lambda s: s["integrator"].update(alpha=-0.4),
                         r"integrator.alpha: alpha must be in \[-1/3, 0\]"),
    "missing ground-motion file": (lambda s: s["ground_motion"]["components"][0].update(file="nope.AT2"),
                                   r"ground-motion file not found: .*nope.AT2"),
    "held load on a DOF T maps": (lambda s: s["substructures"][0]["mapping"]["held_loads"].update(x=10.0),
                                  r"x is held in load control, so its row of transform must be zero"),
    "transform row of the wrong length": (lambda s: s["substructures"][0]["mapping"]["transform"].update(x=[1.0]),
                                          r"transform\['x'\] must be 2 numbers"),
    "unknown local DOF": (lambda s: s["substructures"][0]["mapping"]["transform"].update(w=[1.0, 0.0]),
                          r"unknown DOF 'w'"),
    "unknown global DOF": (lambda s: s["substructures"][1].update(dofs=["deck-z"]), r"unknown dofs \['deck-z'\]"),
    "direction of the wrong length": (lambda s: s["ground_motion"]["components"][0].update(direction=[1.0]),
                                      r"direction must have 2 values"),
    "more steps than the record": (lambda s: s["integrator"].update(steps=5000), r"5000 > the 3999 steps"),
    "two substructures of one name": (lambda s: s["substructures"][1].update(name="pier-1"),
                                      r"names must be unique"),
    "Rayleigh mode beyond the model": (lambda s: s["damping"]["rayleigh"].update(modes=[1, 3]), r"has 2 modes"),
    "bad specimen parameter": (lambda s: s["substructures"][0]["specimen"].update(params={"heigth": 1.0}),
                               r"unknown parameter\(s\) \['heigth'\]"),
    "unknown box preset": (lambda s: s["substructures"][1]["site"].update(preset="tenth"), r"unknown box preset"),
    "negative scale factor": (lambda s: s["substructures"][1]["mapping"].update(force_scale=-1.0),
                              r"force_scale must be a finite number > 0"),
    "not a number": (lambda s: s["integrator"].update(dt_s="fast"), r"integrator.dt_s"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_a_bad_model_file_is_refused_with_a_clear_message(folder, case):
    change, message = BAD[case]
    path = write_json(folder, broken(change))
    with pytest.raises(ModelFileError, match=message) as refused:
        load_model(path)
    assert str(path) in str(refused.value)


def test_unreadable_or_unparsable_files_are_refused(folder):
    with pytest.raises(ModelFileError, match="cannot read"):
        load_model(folder / "absent.json")
    bad = folder / "model.json"
    bad.write_text("{not json")
    with pytest.raises(ModelFileError, match="cannot parse"):
        load_model(bad)
    other = folder / "model.yaml"
    other.write_text("name: x")
    with pytest.raises(ModelFileError, match=r"\.json or \.toml"):
        load_model(other)
