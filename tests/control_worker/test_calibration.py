"""Sensitivity-based external calibration (report §4.3-4.4) on the simulated 1/5th-scale box.

The box's true initial lengths are off by the report's first-iteration
corrections (Table 4.6: 0.873, −0.861, 0.260, 0.110, 2.268, 1.220 mm); the
controller starts from the nominal ones. The sensitivities are compared with
Tables 4.2-4.5 (×10⁻³ mm/mm and degree/mm). The noisy procedure, verification
before and after, runs once for the module.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from independent_kinematics import IndependentKinematics

from control_worker.calibration import CalibrationError
from control_worker.calibration.procedure import CalibrationSettings, calibrate, move
from control_worker.calibration.sensitivity import (TABLE_4_1_PATHS_M, calculated_displacement,
                                                    compute_sensitivity, default_paths,
                                                    sensitivity_matrix, solve_length_errors,
                                                    validate_paths)
from control_worker.calibration.verification import (VerificationResult, cartesian_capacity,
                                                     default_amplitudes, verify)
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.scenarios import start_box
from control_worker.simulation.config import SensorModel, SimulatedBoxConfig, SpecimenModel

GEOMETRY = preset("fifth-scale-left")
INJECTED = np.array([0.873, -0.861, 0.260, 0.110, 2.268, 1.220]) * 1e-3      # Table 4.6, m
STEP = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.3)
NOISE = 1e-5                                                                  # σ 0.01 mm
TO_TABLE = np.array([1e3] * 3 + [180.0 / math.pi] * 3)[:, None]               # SI -> ×10⁻³ table units
# Tables 4.2-4.5, ×10⁻³ mm/mm (rows x, y, z) and ×10⁻³ degree/mm (rows θx, θy, θz).
REPORT_SU = np.array([
    [[-25.377, -12.755, -5.5374, -34.892, 4.517, -1.539], [-41.805, -103.190, 8.166, 66.770, -19.424, 1.799],
     [-97.758, -96.494, 11.679, 61.098, 0.095, 4.675], [-45.244, 45.242, 0, 0, 16.022, -16.018],
     [-2.906, 2.999, 0, -3.053, 2.318, 0.694], [9.143, -9.141, 0, 0, 7.586, -7.585]],
    [[47.090, -47.914, 41.893, -7.938, -27.102, 22.970], [0.274, 0.940, 15.368, 8.940, 6.544, 2.700],
     [-0.141, 1.859, -88.355, 12.132, 25.954, -13.894], [0.428, -0.413, 0, 0, 0.699, -0.724],
     [20.962, -20.964, 0, -0.699, -6.206, 6.906], [0.189, -0.210, 0, 0, 0.336, -0.337]],
    [[-11.029, -0.047, -5.267, 91.251, -11.217, -18.573], [-17.721, 48.254, 8.320, -38.783, -7.194, -4.286],
     [14.037, 14.674, 11.846, -28.660, 5.226, 10.301], [24.506, -24.509, 0, 0, -8.910, 8.914],
     [-2.234, 3.106, 0.164, -1.261, 1.605, -0.629], [2.943, -2.940, 0, 0, -14.411, 14.411]],
    [[-13.197, 12.502, -28.049, 5.586, 20.198, -17.899], [-14.581, 11.896, 0.825, -5.325, 13.334, -39.368],
     [16.152, -15.365, 21.748, -4.660, -39.721, 37.577], [4.431, 3.167, 1.156, -9.445, 3.967, 2.754],
     [23.264, -23.242, -7.544, -1.250, -13.407, 15.083], [2.798, 0.778, 0.013, -18.228, -1.486, 0.875]],
])


def _box(noise: float):
    config = SimulatedBoxConfig(initial_length_errors_m=tuple(INJECTED), specimen=SpecimenModel(kind="none"),
                                sensors=SensorModel(external_noise_m=noise))
    runner = start_box(config, STEP)
    return runner, runner.daq.box.measure_pose_externally


def _sigma(noise: float) -> tuple[float, ...]:
    """σ of one reading of the simulated DMM per DOF (its targets 0.25 m apart)."""
    return (noise,) * 3 + (math.sqrt(2.0) * noise / SensorModel().external_arm_m,) * 3


@pytest.fixture(scope="module")
def told() -> dict:
    """What the ``noisy`` run's verify and calibrate told their ``on_progress``."""
    return {"verify": [], "calibrate": []}


@pytest.fixture(scope="module")
def noisy(told):
    runner, measure = _box(NOISE)
    before = verify(runner, measure, STEP, on_progress=lambda *call: told["verify"].append(call))
    result = calibrate(runner, measure, CalibrationSettings(step=STEP, measurement_sigma=_sigma(NOISE)),
                       on_progress=lambda *call: told["calibrate"].append(call))
    after = verify(runner, measure, STEP)
    return runner, result, before, after


def test_progress_counts_every_stop_and_ends_at_the_total(noisy, told):
    """verify: before each of its 19 stops and after the last; calibrate: each iteration adds
    its 2n + 1 = 9 stops (Table 4.1's four paths) to the total as it begins."""
    _, result, _, _ = noisy
    verified = told["verify"]
    assert [(done, total) for done, total, _ in verified] == [(k, 19) for k in range(20)]
    assert verified[0][2] == "stop 1 of 19: zero" and verified[1][2] == "stop 2 of 19: +x"
    assert verified[-1][2] == "done"
    calibrated = told["calibrate"]
    iterations = len(result.history)
    assert [done for done, _, _ in calibrated] == list(range(9 * iterations)) + [9 * iterations]
    assert [total for _, total, _ in calibrated] == [9 * (k // 9 + 1) for k in range(9 * iterations)] + [
        9 * iterations]
    assert calibrated[9 * iterations - 1][2] == f"iteration {iterations}: stop 9 of 9"


# ---- sensitivity (pure) ---------------------------------------------------------------
def test_default_paths_are_table_4_1_scaled_to_the_box():
    np.testing.assert_array_equal(default_paths(GEOMETRY), np.array(TABLE_4_1_PATHS_M))
    np.testing.assert_allclose(default_paths(preset("full-scale-right")), 5 * np.array(TABLE_4_1_PATHS_M))


@pytest.mark.parametrize("paths, message", [
    ([[0.01, 0, 0, 0, 0]], "shape"),
    ([], "shape"),
    ([[0.01, 0, 0, 0, 0, math.nan]], "NaN"),
    ([[0.0] * 6], "moves no actuator"),
    ([[0.0, 0, 0.03, 0, 0, 0]], "beyond its stroke limit"),
    ([["a", 0, 0, 0, 0, 0]], "six numbers"),
])
def test_bad_paths_are_refused(paths, message):
    with pytest.raises(CalibrationError, match=message):
        validate_paths(paths, GEOMETRY)


def test_sensitivity_matches_report_tables():
    sens = compute_sensitivity(GEOMETRY)
    ours = sens.matrices * TO_TABLE
    # Path 1, the dominant columns εX1, εX2, εZ1 in rows x, y, z: within 5 %.
    np.testing.assert_allclose(ours[0][:3][:, [0, 1, 3]], REPORT_SU[0][:3][:, [0, 1, 3]], rtol=0.05)
    # Tables 4.2 and 4.3 whole; the translation rows of Tables 4.4 and 4.5 (their rotation
    # rows disagree with the translations, e.g. θz/εZ2 on path 3: -30.3 here, -14.4 printed).
    np.testing.assert_allclose(ours[:2], REPORT_SU[:2], rtol=0.15, atol=0.1)
    np.testing.assert_allclose(ours[2:, :3], REPORT_SU[2:, :3], rtol=0.15, atol=0.2)
    # Calculated displacement of path 1 (Table 4.2, mm): -49.084, -3.218, -4.314, no rotation.
    np.testing.assert_allclose(sens.displacements[0] * 1e3, [-49.084, -3.218, -4.314, 0, 0, 0], atol=0.1)
    assert sens.rank == 6
    assert 15.1 / 3 < sens.condition_number < 15.1 * 3          # the report: rank 6, cond 15.1


def test_sensitivity_vanishes_at_zero_stroke():
    assert np.max(np.abs(sensitivity_matrix(GEOMETRY, np.zeros(6)))) < 1e-6


@pytest.mark.parametrize("paths, message", [
    ([TABLE_4_1_PATHS_M[0]], "rank 5 < 6"),
    ([TABLE_4_1_PATHS_M[1]] * 3, "rank 4 < 6"),
    ([TABLE_4_1_PATHS_M[2]], "ill-conditioned"),
])
def test_unobservable_paths_are_refused(paths, message):
    with pytest.raises(CalibrationError, match=message):
        compute_sensitivity(GEOMETRY, paths)


def test_moore_penrose_solution_and_its_sign():
    sens = compute_sensitivity(GEOMETRY)
    known = np.array([1e-4, -2e-4, 3e-4, 0.0, -1e-4, 5e-5])
    exact = sens.extended @ known
    np.testing.assert_allclose(solve_length_errors(sens.extended, exact), known, atol=1e-15)
    np.testing.assert_allclose(solve_length_errors(sens.extended, exact, _sigma(NOISE)), known, atol=1e-15)
    # u^m from the true lengths, u^c from the nominal: εl = SU⁺(u^m − u^c) and l̄ + εl (Eq. 4.19).
    truth = GEOMETRY.with_length_errors(INJECTED)
    lengths = GEOMETRY.initial_lengths_m.copy()
    for _ in range(3):
        current = GEOMETRY.with_initial_lengths(lengths)
        errors = [calculated_displacement(truth, p) - calculated_displacement(current, p)
                  for p in TABLE_4_1_PATHS_M]
        lengths = lengths + solve_length_errors(compute_sensitivity(current).extended, errors)
    np.testing.assert_allclose(lengths - GEOMETRY.initial_lengths_m, INJECTED, atol=1e-9)
    with pytest.raises(CalibrationError, match="24 finite values"):
        solve_length_errors(sens.extended, np.zeros(18))
    with pytest.raises(CalibrationError, match="positive"):
        solve_length_errors(sens.extended, exact, [1e-5] * 3 + [0.0] * 3)


# ---- the procedure on the box ---------------------------------------------------------------
def test_moves_respect_the_increment_limits():
    runner, _ = _box(0.0)
    move(runner, np.array(TABLE_4_1_PATHS_M[0]), STEP, cartesian=False)
    # 45.72 mm of stroke and 49.15 mm of x, at most 80 % of the 10 mm per step limits.
    assert runner.step_count == math.ceil(49.15 / (10 * 0.8))
    np.testing.assert_array_equal(runner.target_strokes, TABLE_4_1_PATHS_M[0])
    move(runner, np.array([0, 0, 0, 0, 0, math.radians(3.0)]), STEP, cartesian=True)
    assert not runner.limits.events


def test_stroke_moves_across_the_workspace_keep_the_pose_increments_within_the_limits():
    """Poses are not linear in the strokes: equal stroke sub-steps of this move from rz −7.3°
    to +7.1° turn the platform 28 % more in the first than on average."""
    runner, _ = _box(0.0)
    si = np.array([1e-3] * 3 + [math.radians(1.0)] * 3)                    # mm and degrees -> SI
    start = np.array([16.695, 6.564, 2.598, 5.860, -4.580, -7.266]) * si
    end = np.array([-17.984, -1.572, -10.658, -7.248, 5.686, 7.085]) * si
    kin = runner.kinematics
    move(runner, kin.inverse(start), STEP, cartesian=False)
    move(runner, kin.inverse(end), STEP, cartesian=False)            # refused before the check
    assert not runner.limits.events
    np.testing.assert_allclose(runner.target_pose, end, atol=1e-9)


def test_rank_deficient_calibration_refused_before_motion():
    runner, measure = _box(0.0)
    with pytest.raises(CalibrationError, match="rank 5 < 6"):
        calibrate(runner, measure, CalibrationSettings(paths_m=(TABLE_4_1_PATHS_M[0],), step=STEP))
    assert runner.step_count == 0


def test_noise_free_recovery():
    runner, measure = _box(0.0)
    result = calibrate(runner, measure, CalibrationSettings(step=STEP, samples=200))
    assert len(result.history) <= 3
    np.testing.assert_allclose(result.recovered_errors_m, INJECTED, atol=1e-5)       # ≤ 0.01 mm
    norms = [it.error_norm for it in result.history]
    assert norms == sorted(norms, reverse=True) and norms[-1] < 1e-2 * norms[0]
    assert runner.kinematics.geometry is result.calibrated
    np.testing.assert_array_equal(runner.target_strokes, np.zeros(6))


def test_noisy_recovery(noisy):
    _, result, _, _ = noisy
    assert len(result.history) <= 3 and result.history[0].applied
    # Reached: within 4.0 µm of every injected error, 8 µm after the first (linear) step.
    np.testing.assert_allclose(result.recovered_errors_m, INJECTED, atol=1.2e-5)
    np.testing.assert_allclose(result.history[0].increment_m, INJECTED, atol=2.5e-5)
    assert result.history[-1].error_norm < 0.02 * result.history[0].error_norm
    np.testing.assert_allclose(result.calibrated.initial_lengths_m,
                               GEOMETRY.initial_lengths_m + result.recovered_errors_m, rtol=0, atol=1e-15)
    doc = json.loads(json.dumps(result.to_dict(), allow_nan=False))
    assert doc["iterations"] == len(doc["iteration_history"]) == len(result.history)
    assert np.array(doc["sensitivity"]).shape == (4, 6, 6) and doc["rank"] == 6
    assert {"increment_m", "error_norm", "applied"} <= set(doc["iteration_history"][0])


def test_accuracy_and_crosstalk_after_calibration(noisy):
    _, _, before, after = noisy
    # Reached: at most 0.012 % of full stroke (θx..θz 0.003-0.007 %), the instrument's σ 0.01 mm
    # on ±20 mm; 0.03 % is what the uncalibrated box shows in y.
    assert np.all(after.max_error_percent_full_stroke <= 0.03)
    assert after.mean_crosstalk <= 0.2 * before.mean_crosstalk                         # ≥ 80 % less
    np.testing.assert_allclose(np.diag(after.crosstalk), 1.0, atol=5e-3)
    assert before.mean_crosstalk > 1e-3                                                # there was some


def test_calibrated_lengths_put_the_true_platform_where_commanded(noisy):
    """The verification's largest errors are at the instrument's noise before and after
    (their sums differ by some 3-20 %), so the gain is checked on the truth instead: the
    strokes each controller commands for the verification poses, and the pose those
    strokes give the true box (the independent model on the true lengths)."""
    _, result, _, _ = noisy
    truth = IndependentKinematics(GEOMETRY.with_length_errors(INJECTED))
    amplitudes = default_amplitudes(GEOMETRY)
    targets = [np.zeros(6)] + [sign * a * np.eye(6)[i] for i, a in enumerate(amplitudes) for sign in (1, -1)]

    def errors(geometry) -> tuple[np.ndarray, np.ndarray]:
        """Largest |true − target| per DOF: absolute, and of the moves from the zero pose."""
        kin = Kinematics(geometry)
        error = np.array([truth.forward(kin.inverse(t), guess=t) - t for t in targets])
        return np.abs(error).max(axis=0), np.abs(error[1:] - error[0]).max(axis=0)

    nominal_absolute, nominal_moves = errors(GEOMETRY)
    calibrated_absolute, calibrated_moves = errors(result.calibrated)
    # Nominal: 0.46-0.93 mm and 4.7-6.4 mrad off; calibrated: ≤ 7.6 µm and 40 µrad.
    assert np.all(nominal_absolute[:3] > 0.3e-3) and np.all(nominal_absolute[3:] > 3e-3)
    assert np.all(calibrated_absolute[:3] <= 15e-6) and np.all(calibrated_absolute[3:] <= 80e-6)
    # The moves (what Table 4.8 measures): 33-57 µm → ≤ 0.3 µm, 0.2-0.4 mrad → ≤ 2.3 µrad.
    assert np.all(calibrated_moves <= nominal_moves / 20)


# ---- verification tables (pure) and refusals -----------------------------------------------------
def test_table_definitions():
    amplitudes = default_amplitudes(GEOMETRY)
    np.testing.assert_allclose(amplitudes, [0.02, 0.01, 0.01] + [math.radians(3.0)] * 3)
    capacity = cartesian_capacity(GEOMETRY)
    np.testing.assert_allclose(capacity[:3], [0.0508, 0.0254, 0.0254])
    targets = VerificationResult(amplitudes, capacity, np.zeros((6, 2, 6))).targets
    displacements = targets.copy()
    displacements[0, 0, 0] += 1.016e-4                     # x overshoots 0.1016 mm at +20 mm
    displacements[3, :, 1] = [2e-4, -2e-4]                 # ±3° in θx moves y by ±0.2 mm
    result = VerificationResult(amplitudes, capacity, displacements)
    assert result.max_error_percent_full_stroke[0] == pytest.approx(0.1)   # of 101.6 mm
    assert result.crosstalk[3, 1] == pytest.approx(0.2 / 3.0)               # mm/°
    assert result.crosstalk[0, 0] == pytest.approx(1.0 + 1.016e-4 / 0.04)
    assert result.mean_crosstalk == pytest.approx(0.2 / 3.0 / 30)
    with pytest.raises(CalibrationError, match="capacity"):
        cartesian_capacity(GEOMETRY.mirrored("my-box"))


def test_verification_amplitude_beyond_strokes_refused():
    runner, measure = _box(0.0)
    with pytest.raises(CalibrationError, match="beyond the limits"):
        verify(runner, measure, STEP, amplitudes=[0.06, 0.01, 0.01, 0.05, 0.05, 0.05])
    with pytest.raises(CalibrationError, match="positive"):
        verify(runner, measure, STEP, amplitudes=[0.02, 0.01, 0.0, 0.05, 0.05, 0.05])
    assert runner.step_count == 0
