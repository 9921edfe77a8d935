"""Ground motions: PEER AT2 and two-column records, baseline correction (report
§7.4.3), components with directions and scales, resampled to the time step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from backend.hybrid.ground_motion import (G_M_PER_S2, GroundMotion, GroundMotionError, Record,
                                          baseline_correct, integrate_trapezoid, read_at2, read_record,
                                          read_two_column, record_steps)

RECORDS = Path(__file__).resolve().parents[2] / "examples/ground-motions"
EL_CENTRO = RECORDS / "ImperialValley1940_ElCentroArray9_180.AT2"
RINALDI_228 = RECORDS / "Northridge1994_RinaldiReceivingSta_228.AT2"


@pytest.mark.parametrize("path, npts, pga_g, peak_time_s", [
    (EL_CENTRO, 4000, -0.3128806, 2.15),
    (RINALDI_228, 1991, -0.8740596, 2.56),
])
def test_at2_records_read_in_m_per_s2(path, npts, pga_g, peak_time_s):
    """The values of examples/ground-motions/README.md: NPTS, DT 0.01 s, the PGA and its time."""
    record = read_at2(path)
    acc = record.acceleration_m_s2
    assert len(acc) == npts and record.dt_s == 0.01
    peak = int(np.argmax(np.abs(acc)))
    assert acc[peak] == pytest.approx(pga_g * G_M_PER_S2, rel=1e-12)
    assert peak * record.dt_s == pytest.approx(peak_time_s)


def test_a_truncated_or_headerless_at2_is_refused(tmp_path):
    lines = EL_CENTRO.read_text().splitlines()
    truncated = tmp_path / "short.AT2"
    truncated.write_text("\n".join(lines[:-3]) + "\n")
    with pytest.raises(GroundMotionError, match="NPTS=4000"):
        read_at2(truncated)
    headerless = tmp_path / "bare.AT2"
    headerless.write_text("\n".join(lines[4:]) + "\n")
    with pytest.raises(GroundMotionError, match="line 4"):
        read_at2(headerless)
    with pytest.raises(GroundMotionError, match="cannot read"):
        read_at2(tmp_path / "missing.AT2")


def test_two_column_csv_with_a_header_and_units_of_g(tmp_path):
    path = tmp_path / "motion.csv"
    path.write_text("time_s,acc_g\n# a comment\n0.0,0.0\n0.02,0.1\n0.04,-0.2\n0.06,0.05\n")
    record = read_two_column(path, units="g")
    assert record.dt_s == pytest.approx(0.02)
    np.testing.assert_allclose(record.acceleration_m_s2, np.array([0.0, 0.1, -0.2, 0.05]) * G_M_PER_S2)
    spaces = tmp_path / "motion.txt"
    spaces.write_text("0 0\n0.01 1.5\n0.02 -2.5\n")
    np.testing.assert_allclose(read_record(spaces, "two-column").acceleration_m_s2, [0.0, 1.5, -2.5])


@pytest.mark.parametrize("text, message", [
    ("0 0\n0.01 1\n0.03 2\n", "evenly spaced"),
    ("0.5 0\n0.51 1\n0.52 2\n", "start at 0"),
    ("0 0\n0.01 1 7\n", "two columns"),
    ("0 0\n0.01 x\n", "line 2"),
    ("0 0\n", "at least two"),
])
def test_a_bad_two_column_file_is_refused(tmp_path, text, message):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(GroundMotionError, match=message):
        read_two_column(path)


def test_units_and_format_are_checked(tmp_path):
    with pytest.raises(GroundMotionError, match="in g"):
        read_record(EL_CENTRO, "at2", "m/s2")
    with pytest.raises(GroundMotionError, match="unknown format"):
        read_record(EL_CENTRO, "smc")


def test_baseline_correction_removes_the_residual_displacement():
    """A linear acceleration baseline added to El Centro (a drifting sensor: 2 mm/s² plus a
    slope) leaves 1.6 m of ground displacement at the end; corrected, the end displacement
    and velocity are zero and the original record comes back."""
    original = read_at2(EL_CENTRO)
    t = np.arange(len(original.acceleration_m_s2)) * original.dt_s
    drifting = Record(original.dt_s, original.acceleration_m_s2 + 2e-3 + 5e-5 * t)
    v, d = integrate_trapezoid(drifting.acceleration_m_s2, drifting.dt_s)
    assert abs(d[-1]) > 1.0
    corrected = baseline_correct(drifting)
    v, d = integrate_trapezoid(corrected.acceleration_m_s2, corrected.dt_s)
    assert abs(v[-1]) < 1e-12 and abs(d[-1]) < 1e-12
    pga = np.max(np.abs(original.acceleration_m_s2))
    assert np.max(np.abs(corrected.acceleration_m_s2 - original.acceleration_m_s2)) < 1e-5 * pga


def test_two_components_with_directions_give_the_effective_force():
    """f = −M·Σ ι_c·a_c on three DOFs, the components resampled to Δt = 0.005 s and zero
    after their end."""
    a = Record(0.01, np.array([0.0, 1.0, 2.0, 3.0]))
    b = Record(0.02, np.array([0.0, -2.0]))
    mass = np.diag([10.0, 20.0, 5.0])
    directions = [[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]]
    motion = GroundMotion([a, b], directions, mass, 0.005, 8)
    np.testing.assert_allclose(motion.accelerations[:, 0], [0, 0.5, 1, 1.5, 2, 2.5, 3, 0, 0])
    np.testing.assert_allclose(motion.accelerations[:, 1], [0, -0.5, -1, -1.5, -2, 0, 0, 0, 0])
    step = 3
    expected = -mass @ (np.array(directions).T @ motion.accelerations[step])
    np.testing.assert_allclose(motion.force(step), expected)
    assert record_steps(a, 0.005) == 6 and record_steps(b, 0.01) == 2
