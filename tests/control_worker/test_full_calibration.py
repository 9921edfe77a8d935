"""Calibration against errors the six-length method does not model.

The simulated box gets pin-position errors (σ 0.5 mm per coordinate), LVDT
gain errors (σ 0.2 %), a misaligned external instrument (σ 1 mm, 1 mrad) and a
bias of its readings, all seeded. The report's six-length method and the full
kinematic calibration run on it, and both are verified by the true pose at
combined poses that neither used. The six-length method must stay well short
of the full one there, which it would not if the box had only length errors
(the control case below shows it then reaches the same accuracy).
"""

from __future__ import annotations

import numpy as np
import pytest

from control_worker.calibration.full import (FullCalibrationSettings, KinematicModel, adopt_calibration,
                                             calibrate_full, identify, parameter_names, random_poses)
from control_worker.calibration.procedure import CalibrationSettings, calibrate, move
from control_worker.calibration.sensitivity import CalibrationError
from control_worker.calibration.verification import verify_poses
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.rigid_motion import rigid_motion_basis
from control_worker.scenarios import start_box
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import KinematicErrorModel, SimulatedBoxConfig, SpecimenModel

STEP = RampHoldSettings(ramp_time_s=0.3, hold_time_s=0.1)
VERIFY_STEP = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2)   # faster ramps end 10-20 µm off
ERRORS = dict(pin_sigma_m=5e-4, lvdt_gain_sigma=2e-3, frame_sigma_m=1e-3, frame_sigma_rad=1e-3,
              external_bias_m=1e-5)
TARGET_PERCENT = 0.05          # of full stroke, every axis, held-out poses
FAST_FULL = dict(poses=24, samples=100, step=STEP)


def _config(seed: int, unmodelled: bool = True) -> SimulatedBoxConfig:
    lengths = tuple(np.random.default_rng(seed).normal(0.0, 1e-3, 6))
    errors = KinematicErrorModel(**ERRORS, seed=seed) if unmodelled else KinematicErrorModel()
    return SimulatedBoxConfig(specimen=SpecimenModel(kind="none"), seed=seed,
                              initial_length_errors_m=lengths, errors=errors)


def _held_out(runner, seed: int) -> np.ndarray:
    return random_poses(runner.kinematics.geometry, 6, np.random.default_rng(10_000 + seed), 0.5, 0.8)


def _true_pose(runner):
    box = runner.daq.box if hasattr(runner.daq, "box") else runner.daq.daq.box
    return lambda: np.array(box.pose)


def _six_length(seed: int, unmodelled: bool = True) -> np.ndarray:
    runner = start_box(_config(seed, unmodelled), STEP)
    held_out, truth = _held_out(runner, seed), _true_pose(runner)
    calibrate(runner, runner.daq.box.measure_pose_externally, CalibrationSettings(samples=100, step=STEP))
    return verify_poses(runner, truth, held_out, VERIFY_STEP, samples=50).max_error_percent_full_stroke


# ---- the box's errors -----------------------------------------------------------------

def test_errors_are_off_by_default():
    box = SimulatedBox(SimulatedBoxConfig(specimen=SpecimenModel(kind="none")))
    nominal = preset("fifth-scale-left")
    np.testing.assert_array_equal(box.true_geometry.base_pins_m, nominal.base_pins_m)
    np.testing.assert_array_equal(box.true_geometry.platform_pins_m, nominal.platform_pins_m)
    assert box.piston_strokes([0.01, -0.02, 0.003, 0.0, 0.004, -0.005]) == [0.01, -0.02, 0.003, 0.0, 0.004, -0.005]
    for value in (box.errors.frame, box.errors.bias, box.errors.lvdt_gains):
        assert not np.any(value)


def test_errors_are_seeded_and_define_the_box_frame():
    def draw(seed):
        return SimulatedBox(_config(seed)).errors

    a, b, c = draw(3), draw(3), draw(4)
    np.testing.assert_array_equal(a.platform_pins_m, b.platform_pins_m)
    np.testing.assert_array_equal(a.lvdt_gains, b.lvdt_gains)
    assert not np.allclose(a.platform_pins_m, c.platform_pins_m)
    assert 1e-4 < np.std(a.platform_pins_m) < 1.5e-3 and 3e-4 < np.std(a.lvdt_gains) < 6e-3
    # The box frame is where the base pins fit best: their errors have no rigid part.
    basis = rigid_motion_basis(preset("fifth-scale-left").base_pins_m)
    assert np.max(np.abs(basis.T @ a.base_pins_m.reshape(-1))) < 1e-15
    assert np.std(a.base_pins_m) > 1e-4


def test_lvdts_read_the_gain_times_the_piston_stroke_and_the_instrument_its_own_frame():
    config = _config(5).model_copy(update={"sensors": _config(5).sensors.model_copy(
        update={"external_noise_m": 0.0, "lvdt_noise_m": 0.0})})
    runner = start_box(config, STEP)
    box = runner.daq.box
    move(runner, [0.02, 0.02, 0.01, -0.01, 0.005, 0.0], STEP, cartesian=False)
    readings, pistons = np.array(box.actuators.strokes), np.array(box.piston_strokes(box.actuators.strokes))
    np.testing.assert_allclose(readings, (1.0 + box.errors.lvdt_gains) * pistons, rtol=1e-12)
    np.testing.assert_allclose(box.pose, Kinematics(box.true_geometry).forward(pistons), atol=1e-9)
    expected = box.errors.to_instrument(box.pose) + box.errors.bias
    np.testing.assert_allclose(box.measure_pose_externally(), expected, atol=1e-15)
    assert np.linalg.norm(expected[:3] - box.pose[:3]) > 1e-4          # the misalignment shows


# ---- identification on synthetic data ---------------------------------------------------

def _synthetic(theta, poses_count=30, seed=0):
    """Exact readings of the box θ at random poses, and those poses as the instrument sees them."""
    nominal = preset("fifth-scale-left")
    model = KinematicModel(nominal, np.zeros(3))
    poses = random_poses(nominal, poses_count, np.random.default_rng(seed), 0.5, 0.9)
    # Readings from the model itself at the instrument poses of the true θ (closed form, Eq. 4.9).
    return model, poses, model.readings(theta, poses)


def _gauge_free_theta(seed=1):
    rng = np.random.default_rng(seed)
    theta = np.concatenate((rng.normal(0, 5e-4, 36), rng.normal(0, 1e-3, 6), rng.normal(0, 2e-3, 6),
                            rng.normal(0, 1e-3, 6)))
    basis = rigid_motion_basis(preset("fifth-scale-left").base_pins_m)
    theta[:18] -= basis @ (basis.T @ theta[:18])
    return theta


def test_identification_recovers_every_parameter_in_the_gauge_and_reports_the_null_space():
    theta = _gauge_free_theta()
    model, poses, readings = _synthetic(theta)
    result = identify(model, poses, readings, FullCalibrationSettings())
    np.testing.assert_allclose(result.theta, theta, atol=1e-9)
    assert result.rank == 48 and result.null_space.shape == (54, 6)
    names = np.array(parameter_names())
    hidden = set(names[~result.identifiable])
    assert hidden == {n for n in names if n.startswith(("base_pin_", "instrument_frame_"))}
    assert result.residual_rms_m < 1e-12


def test_too_few_poses_are_refused_by_the_rank_and_condition_check():
    theta = _gauge_free_theta()
    model, poses, readings = _synthetic(theta, poses_count=9)
    repeated = np.repeat(poses[:3], 3, axis=0)                    # nine stops, three distinct poses
    with pytest.raises(CalibrationError, match="rank"):
        identify(model, repeated, model.readings(theta, repeated), FullCalibrationSettings())
    with pytest.raises(CalibrationError, match="at least 9"):
        identify(model, poses[:8], readings[:8], FullCalibrationSettings())
    with pytest.raises(CalibrationError, match="NaN"):
        identify(model, poses, np.where(readings > 0, np.nan, readings), FullCalibrationSettings())


# ---- on the simulated box, held-out poses --------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_calibration_reaches_the_target_where_the_six_length_method_does_not(seed):
    runner = start_box(_config(seed), STEP)
    held_out, truth = _held_out(runner, seed), _true_pose(runner)
    before = verify_poses(runner, truth, held_out, VERIFY_STEP, samples=50).max_error_percent_full_stroke
    result = calibrate_full(runner, runner.daq.box.measure_pose_externally,
                            FullCalibrationSettings(seed=seed, **FAST_FULL))
    assert not np.any(np.all(np.isclose(result.poses[:, None, :], held_out[None, :, :]), axis=2))
    adopt_calibration(runner, result)
    full = verify_poses(runner, truth, held_out, VERIFY_STEP, samples=50).max_error_percent_full_stroke
    six = _six_length(seed)
    assert np.all(full <= TARGET_PERCENT), full
    assert np.max(before) > 0.1
    # The six-length method cannot absorb pin, gain and frame errors: it stays far above.
    assert np.max(six) > 2.0 * TARGET_PERCENT and np.max(six) > 3.0 * np.max(full), (six, full)


def test_with_only_length_errors_the_six_length_method_reaches_the_target():
    """The control case: this is why the test above can fail (it needs the unmodelled errors)."""
    assert np.all(_six_length(0, unmodelled=False) <= TARGET_PERCENT)
