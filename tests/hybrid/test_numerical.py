"""Numerical substructures: a specimen model at prototype scale through a Mapping
(u = s_d·T·d, r = s_f·Tᵀ·F, K^I = s_f·s_d·Tᵀ·K·T), its held loads solved locally."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backend.gateway.mapping import Mapping
from backend.hybrid.numerical import HybridStepFailed, NumericalSubstructure, Substructure
from control_worker.simulation.specimens import make_specimen

AXIAL_N = 4448.0          # the report's RC pier test compression (§5.3.3)


def pier_mapping(held=True):
    """Deck x, y and a rotation about the deck's vertical axis onto the pier top's x, y, rz."""
    t = np.zeros((6, 3))
    t[0, 0] = t[1, 1] = 1.0
    t[5, 2] = 1.0
    return Mapping(t, displacement_scale=0.2, force_scale=25.0, held_loads={2: AXIAL_N} if held else {})


def pier(held=True, **options):
    return NumericalSubstructure("pier", [3, 4, 7], make_specimen("rc-pier"), pier_mapping(held), **options)


def path_through(points, pieces):
    """The straight path through ``points`` in ``pieces`` increments per leg."""
    out, last = [], np.zeros(len(points[0]))
    for point in points:
        point = np.asarray(point, dtype=float)
        out += [last + (point - last) * (i / pieces) for i in range(1, pieces + 1)]
        last = point
    return out


def test_it_is_a_substructure():
    assert isinstance(pier(), Substructure)


def test_a_linear_column_is_s_f_transpose_k_s_d_t():
    k = make_specimen("linear-beam-column").elastic_stiffness()
    t = np.zeros((6, 2))
    t[0] = (1.0, -0.5)
    t[4] = (0.0, 2.0)
    mapping = Mapping(t, displacement_scale=0.05, force_scale=400.0)
    sub = NumericalSubstructure("column", [0, 2], make_specimen("linear-beam-column"), mapping)
    d = np.array([0.01, -0.004])
    np.testing.assert_allclose(sub.restoring_force(d), 400.0 * t.T @ k @ (0.05 * t @ d), rtol=1e-12)
    np.testing.assert_allclose(sub.initial_stiffness(), 400.0 * 0.05 * t.T @ k @ t, rtol=1e-12)
    record = sub.last_record()
    np.testing.assert_allclose(record["measured"], 0.05 * t @ d)
    assert record["iterations"] == 0 and record["converged"] is True


def test_the_held_axial_load_is_met_at_every_step_while_the_pier_yields():
    """A cyclic orbit of ±3 yield drifts at the pier top: Fz stays at 4448 N while z
    creeps (shortening, P-Δ), and the loop dissipates energy."""
    sub = pier()
    yield_drift = 1.2e-3 / 0.2       # prototype m
    orbit = [[3 * yield_drift * math.cos(a), 3 * yield_drift * math.sin(a), 0.002 * math.sin(a)]
             for a in np.linspace(0.0, 4 * math.pi, 81)]
    work, last_d, last_r = 0.0, np.zeros(3), np.zeros(3)
    z = []
    for d in path_through([[0.0, 0.0, 0.0]] + orbit, 1):
        r = sub.restoring_force(d)
        record = sub.last_record()
        assert record["loads"][2] == pytest.approx(AXIAL_N, abs=1e-3)
        assert record["target"][2] == AXIAL_N
        z.append(record["measured"][2])
        work += 0.5 * (r + last_r) @ (d - last_d)
        last_d, last_r = d, r
    assert work > 0.0
    assert z[-1] > z[1] + 1e-6         # axial shortening under the held compression


def test_initial_stiffness_is_the_tangent_with_the_axial_load_free():
    """K^I against central differences of the restoring force at 1 µm (fresh piers each
    time), z free at its held load: the same but for the held compression's P-Δ, which
    the elastic K^I leaves out (N·1.2/L at the pier top: 0.23 % of the lateral stiffness)."""
    k = pier().initial_stiffness()
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        column = (pier().restoring_force(e) - pier().restoring_force(-e)) / (2 * h)
        expected = k[:, j].copy()
        if j < 2:
            expected[j] -= 25.0 * 0.2 * AXIAL_N * 1.2 / 0.305
        np.testing.assert_allclose(column, expected, rtol=1e-4, atol=1e-6 * np.max(np.abs(k)))


def test_large_hybrid_steps_are_sub_stepped_at_the_specimen():
    """Three big steps (5 yield drifts each) give the forces of a 200-increment path within
    0.1 %; without sub-steps the one-step radial return is off by more than 1 %."""
    corners = [[0.03, 0.01, 0.0], [-0.03, 0.0, 0.0], [0.0, 0.0, 0.0]]
    fine = pier()
    reference = [fine.restoring_force(d) for d in path_through(corners, 200)][199::200]
    coarse, unsplit = pier(), pier(max_substep=(1.0,) * 6)
    scale = np.max(np.abs(reference))
    errors = [np.max(np.abs(coarse.restoring_force(np.array(d)) - r)) / scale for d, r in zip(corners, reference)]
    assert max(errors) < 1e-3
    errors = [np.max(np.abs(unsplit.restoring_force(np.array(d)) - r)) / scale for d, r in zip(corners, reference)]
    assert max(errors) > 1e-2


def test_replaying_the_same_displacements_gives_the_same_forces():
    first, second = pier(), pier()
    path = path_through([[0.02, 0.0, 0.0], [-0.02, 0.01, 0.001], [0.0, 0.0, 0.0]], 7)
    a = [first.restoring_force(d) for d in path]
    b = [second.restoring_force(d) for d in path]
    np.testing.assert_array_equal(np.array(a), np.array(b))


def test_bad_displacements_fail_the_step_and_a_mismatched_mapping_is_refused():
    sub = pier()
    with pytest.raises(HybridStepFailed, match="3 finite values"):
        sub.restoring_force([0.0, math.nan, 0.0])
    with pytest.raises(HybridStepFailed, match="3 finite values"):
        sub.restoring_force([0.0, 0.0])
    assert sub.last_record() == {}
    with pytest.raises(ValueError, match="3 columns for 2 global DOFs"):
        NumericalSubstructure("pier", [0, 1], make_specimen("rc-pier"), pier_mapping())


def test_a_held_load_the_specimen_cannot_carry_fails_the_step():
    """60 kN of tension on a pier that yields at 30.3 kN: Newton cannot meet it."""
    t = np.zeros((6, 1))
    t[0, 0] = 1.0
    sub = NumericalSubstructure("pier", [0], make_specimen("rc-pier"), Mapping(t, held_loads={2: -60e3}))
    with pytest.raises(HybridStepFailed, match="held loads not met"):
        sub.restoring_force([0.0])
