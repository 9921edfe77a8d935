"""The element ↔ control-point mapping: T, scale factors (§8.3.1), held load DOFs
(§8.3.3), and its JSON file (``--openfresco-map FILE``)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from backend.gateway.mapping import MappingError, default_mapping, load_mapping, mapping_from_dict

K = np.diag([1.0e6, 2.0e6, 1.0e7, 1.0e4, 2.0e4, 3.0e4])


def test_the_default_drives_x_with_the_difference_of_two_nodes():
    mapping = default_mapping()
    assert mapping.control_target([0.001, 0.004]) == pytest.approx([0.003, 0, 0, 0, 0, 0])
    assert mapping.modes == ["displacement"] * 6
    np.testing.assert_allclose(mapping.element_force([10.0, 99, 99, 99, 99, 99]), [-10.0, 10.0])
    np.testing.assert_allclose(mapping.element_stiffness(K), 1.0e6 * np.array([[1, -1], [-1, 1]]))


def test_a_pier_at_prototype_scale_with_its_axial_load_held():
    mapping = mapping_from_dict({
        "element_dofs": 3, "transform": {"x": [1, 0, 0], "y": [0, 1, 0], "ry": [0, 0, -1]},
        "displacement_scale": 0.05, "force_scale": 400.0, "held_loads": {"z": 12.5e3}})
    d = np.array([0.02, -0.01, 0.003])
    target = mapping.control_target(d, origin=[0, 0, 0.0001, 0, 0, 0])
    assert target == pytest.approx([0.001, -0.0005, 12.5e3, 0, -0.00015, 0])         # u = s_d·T·d, z held
    assert mapping.modes[2] == "load"
    loads = np.array([100.0, 200.0, 12.5e3, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(mapping.element_force(loads), 400.0 * np.array([100.0, 200.0, -2.0]))
    k_e = mapping.element_stiffness(K)
    np.testing.assert_allclose(k_e, 400.0 * 0.05 * np.diag([1.0e6, 2.0e6, 2.0e4]))   # s_f·s_d·Tᵀ·K·T


def test_the_element_stiffness_predicts_the_element_force_of_a_spring_at_the_control_point():
    """What the coordinator is told (K_e) must be what the box answers: for a spring K at
    the control point, F_e(d) = s_f·Tᵀ·K·(s_d·T·d) = K_e·d, whatever the scale factors."""
    mapping = mapping_from_dict({
        "element_dofs": 3, "transform": {"x": [1, 0, 0], "y": [0.5, 1, 0], "ry": [0, 0, -1]},
        "displacement_scale": 0.2, "force_scale": 25.0})
    rng = np.random.default_rng(3)
    spring = K + 0.1 * np.diag(np.diag(K)) @ rng.uniform(-1, 1, (6, 6))
    for d in rng.uniform(-0.01, 0.01, (5, 3)):
        answered = mapping.element_force(spring @ np.array(mapping.control_target(d)))
        np.testing.assert_allclose(mapping.element_stiffness(spring) @ d, answered, rtol=1e-12)


def test_a_held_dof_adds_no_stiffness_to_the_element():
    mapping = mapping_from_dict({"element_dofs": 1, "transform": {"z": [1]}, "held_loads": {"z": 5.0}})
    assert mapping.element_stiffness(K).tolist() == [[0.0]]
    assert mapping.control_target([0.5]) == [0, 0, 5.0, 0, 0, 0]


@pytest.mark.parametrize("spec, message", [
    ([], "JSON object"),
    ({"element_dofs": 2, "transform": {"x": [1, -1]}, "scale": 2}, "unknown keys: scale"),
    ({"element_dofs": 0, "transform": {"x": []}}, "element_dofs"),
    ({"element_dofs": True, "transform": {"x": [1]}}, "element_dofs"),
    ({"element_dofs": 2, "transform": {}}, "transform must be an object"),
    ({"element_dofs": 2, "transform": {"w": [1, -1]}}, "unknown DOF 'w'"),
    ({"element_dofs": 2, "transform": {"x": [1]}}, "must be 2 numbers"),
    ({"element_dofs": 2, "transform": {"x": [1, float("nan")]}}, "must be 2 numbers"),
    ({"element_dofs": 2, "transform": {"x": [1, -1]}, "displacement_scale": 0}, "displacement_scale"),
    ({"element_dofs": 2, "transform": {"x": [1, -1]}, "force_scale": "10"}, "force_scale"),
    ({"element_dofs": 2, "transform": {"x": [1, -1]}, "held_loads": {"z": None}}, "held_loads"),
    ({"element_dofs": 2, "transform": {"x": [1, -1]}, "held_loads": {"q": 1.0}}, "held_loads"),
])
def test_bad_mappings_say_what_is_wrong(spec, message):
    with pytest.raises(MappingError, match=message):
        mapping_from_dict(spec)


def test_a_mapping_file_loads_and_its_errors_name_the_file(tmp_path):
    good = tmp_path / "map.json"
    good.write_text(json.dumps({"element_dofs": 2, "transform": {"y": [-1, 1]}, "force_scale": 2.0}))
    mapping = load_mapping(good)
    assert mapping.control_target([0, 0.001])[1] == pytest.approx(0.001)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(MappingError, match="bad.json: not JSON"):
        load_mapping(tmp_path / "bad.json")
    with pytest.raises(MappingError, match="missing.json: cannot read"):
        load_mapping(tmp_path / "missing.json")
    (tmp_path / "wrong.json").write_text(json.dumps({"element_dofs": 2, "transform": {"x": [1]}}))
    with pytest.raises(MappingError, match="wrong.json: transform"):
        load_mapping(tmp_path / "wrong.json")


def test_a_trial_of_the_wrong_length_is_refused():
    with pytest.raises(MappingError, match="2 basic DOFs"):
        default_mapping().control_target([0.1, 0.2, 0.3])


def test_serve_refuses_a_bad_mapping_file_before_starting_anything(tmp_path):
    bad = tmp_path / "map.json"
    bad.write_text(json.dumps({"element_dofs": 2, "transform": {"x": [1, -1]}, "force_scale": -1}))
    done = subprocess.run([sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(tmp_path / "data"),
                           "--openfresco-map", str(bad)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "map.json: force_scale must be a finite number > 0" in done.stderr
    assert not (tmp_path / "data").exists()
