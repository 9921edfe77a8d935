"""The full kinematic calibration as a worker plan, on the virtual clock.

The simulated box has the errors the six-length method does not model (pin
positions σ 0.5 mm, LVDT gains σ 0.2 %, a misaligned instrument σ 1 mm and
1 mrad, a bias of its readings) besides its length errors. The worker's plan
designs the poses within its limits, drives them, identifies, and verifies
before and after on held-out poses; every stop goes to the step journal.
Accepting the result (a configuration with pins, lengths and LVDT gains) makes
a restarted worker put the box where it is told to within 0.05 % of full
stroke, measured by the simulation's true pose.
"""

from __future__ import annotations

import concurrent.futures
import time

import numpy as np
import pytest

from control_worker.calibration import full
from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.calibration.procedure import move_requests
from control_worker.calibration.sensitivity import CalibrationError, default_paths
from control_worker.calibration.verification import cartesian_capacity
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.limit_settings import BandSettings, LimitSettings
from control_worker.limits import LimitViolation
from control_worker.simulation.config import KinematicErrorModel, SimulatedBoxConfig, SpecimenModel
from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import CommandError, Worker
from worker_harness import run_ticks, virtual_worker

SEED = 0
ERRORS = dict(pin_sigma_m=5e-4, lvdt_gain_sigma=2e-3, frame_sigma_m=1e-3, frame_sigma_rad=1e-3,
              external_bias_m=1e-5)
TARGET_PERCENT = 0.05              # of full stroke, every axis, held-out poses
FULL = {"method": "full", "poses": 24, "samples": 100, "step": {"ramp_time_s": 0.3, "hold_time_s": 0.1},
        "verification": {"poses": 6, "samples": 50}}
MOVE = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2)


def _config(**update) -> WorkerConfig:
    lengths = tuple(np.random.default_rng(SEED).normal(0.0, 1e-3, 6))
    box = SimulatedBoxConfig(specimen=SpecimenModel(kind="none"), seed=SEED, initial_length_errors_m=lengths,
                             errors=KinematicErrorModel(**ERRORS, seed=SEED))
    return WorkerConfig(heartbeat_timeout_s=0, box=box, **update)


def _run_plan(worker: Worker, max_ticks: int = 1_000_000) -> None:
    for _ in range(max_ticks // 100):
        if worker.plan is None:
            return
        if worker._computing is not None:       # the design or identification, on its own thread
            concurrent.futures.wait([worker._computing], timeout=120)
        run_ticks(worker, 100)
    raise AssertionError("the plan did not end")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One full calibration, shared: (worker, its pending result)."""
    w = virtual_worker(tmp_path_factory.mktemp("full"), _config())
    assert w._calibrate(FULL)["started"] == "calibrate"
    _run_plan(w)
    result = w._calibration_status({})
    assert result["state"] == "pending", w.fault_reason
    yield w, result
    w.close()


def _rms(values) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def _accepted(worker: Worker, result: dict) -> dict:
    document = worker.config.model_dump(mode="json")
    document["calibration"] = result["calibration_after"]
    return document


def test_the_result_reports_every_parameter_true_identified_identifiable(calibrated):
    worker, result = calibrated
    assert result["method"] == "full" and result["identification_rank"] == 48
    parameters = {p["name"]: p for p in result["parameters"]}
    assert list(parameters) == full.parameter_names()
    assert all({"true", "identified", "identifiable"} <= set(p) for p in parameters.values())
    hidden = {name for name, p in parameters.items() if not p["identifiable"]}
    assert hidden == {n for n in parameters if n.startswith(("base_pin_", "instrument_frame_"))}   # the gauge
    # Gains and platform pins come out well. An initial length and its base pin's
    # coordinate along the actuator are nearly one parameter (only the actuator's
    # swing of a few degrees tells them apart): each alone is ~0.3 mm off, their
    # effect on the pose is what the verification below checks.
    for name in ("lvdt_gain_", "platform_pin_"):
        true, found = zip(*[(p["true"], p["identified"]) for n, p in parameters.items() if n.startswith(name)])
        assert _rms(np.subtract(found, true)) < 0.5 * _rms(true), name     # most of the error identified
    # the geometry in use is still the nominal one until an admin accepts
    np.testing.assert_array_equal(worker.runner.kinematics.geometry.platform_pins_m,
                                  preset("fifth-scale-left").platform_pins_m)
    assert not isinstance(worker.runner.daq, GainCorrectedDaq)


def test_the_instrument_frame_is_kept_with_the_result_not_in_the_box_geometry(calibrated):
    _, result = calibrated
    assert set(result["calibration_after"]) == {"initial_lengths_m", "base_pins_m", "platform_pins_m", "lvdt_gains"}
    frame = result["instrument_frame"]
    identified = [p["identified"] for p in result["parameters"] if p["name"].startswith("instrument_frame_")]
    assert frame["offset_m"] + frame["angles_rad"] == identified
    # In the gauge with the base pins: determined together with them, not alone.
    assert not any(p["identifiable"] for p in result["parameters"] if p["name"].startswith("instrument_frame_"))


def test_fresh_verification_before_and_after_on_held_out_poses(calibrated):
    _, result = calibrated
    tables = result["verification"]
    for table in ("before", "after"):
        assert np.shape(tables["table_4_7_crosstalk"][table]) == (6, 6)
        assert np.shape(tables["table_4_8_accuracy"][f"percent_full_stroke_{table}"]) == (6,)
    held_out = np.array(tables["verification_poses"])
    assert held_out.shape == (6, 6)
    assert len(result["table_4_6_initial_lengths"]["change_m"]) == 6
    identification = np.array(result["identification_poses"])
    assert not np.any(np.all(np.isclose(identification[:, None], held_out[None]), axis=2))
    before = np.array(tables["verification_percent_full_stroke_before"])
    after = np.array(tables["verification_percent_full_stroke_after"])
    assert np.max(before) > 0.1, before              # the box's errors show before
    assert np.all(after <= TARGET_PERCENT), after
    assert tables["table_4_7_crosstalk"]["mean_after"] < 0.5 * tables["table_4_7_crosstalk"]["mean_before"]


def test_every_stop_is_in_the_step_journal(calibrated):
    worker, result = calibrated
    expected = result["stops_journaled"]
    deadline = time.monotonic() + 30.0
    while True:                        # the journal's own thread writes them (fsyncs)
        entries = [e for e in worker.journal.unacknowledged() if "calibration" in e["record"]]
        if len(entries) >= expected or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    stops = [e["record"]["calibration"] for e in entries]
    assert [s["stop"] for s in stops] == list(range(expected))
    phases = [s["phase"] for s in stops]
    assert phases.count("identification") == FULL["poses"]
    # zero, then per axis +a, −a and zero (19), then per held-out pose the pose and zero (12)
    assert phases.count("verification-before") == phases.count("verification-after") == 19 + 2 * 6
    assert all(len(s["external_pose"]) == 6 and None not in s["external_pose"] for s in stops)
    assert all(e["record"]["kind"] == "step" for e in entries)       # archived like any step


def _true_displacements(worker: Worker, poses) -> np.ndarray:
    """Move to each pose and back to zero; the true displacement at each, from the zero pose."""
    box = worker.daq.box

    def at(pose) -> np.ndarray:
        worker._start_plan("move", move_requests(worker.runner, pose, MOVE, cartesian=True))
        _run_plan(worker)
        assert not worker.fault, worker.fault_reason
        samples = []
        for _ in range(50):
            run_ticks(worker, 1)
            samples.append(box.pose)
        return np.mean(samples, axis=0)

    zero = np.zeros(6)
    before, out = at(zero), []
    for pose in poses:
        stop, after = at(pose), at(zero)
        out.append(stop - (before + after) / 2.0)
        before = after
    return np.array(out)


def test_a_restarted_worker_with_the_accepted_configuration_applies_pins_and_gains(calibrated, tmp_path):
    worker, result = calibrated
    config = WorkerConfig.model_validate(_accepted(worker, result))
    gains = np.array(config.calibration.lvdt_gains)
    restarted = virtual_worker(tmp_path, config)
    try:
        daq = restarted.runner.daq
        assert isinstance(daq, GainCorrectedDaq) and daq.daq is restarted.daq
        np.testing.assert_array_equal(daq.gains, gains)
        np.testing.assert_array_equal(restarted.runner.kinematics.geometry.base_pins_m,
                                      config.calibration.base_pins_m)
        held_out = np.array(result["verification"]["verification_poses"])
        errors = np.abs(_true_displacements(restarted, held_out) - held_out)
        percent = 100.0 * np.max(errors, axis=0) / (2.0 * cartesian_capacity(preset("fifth-scale-left")))
        assert np.all(percent <= TARGET_PERCENT), percent
        # the readings the controller works in are the LVDTs' divided by 1 + g
        restarted._start_plan("move", move_requests(restarted.runner, held_out[0], MOVE, cartesian=True))
        _run_plan(restarted)
        raw, corrected = [], []
        for _ in range(100):
            run_ticks(restarted, 1)
            raw.append(restarted.daq.read_strokes())
            corrected.append(daq.read_strokes())
        raw, corrected = np.mean(raw, axis=0), np.mean(corrected, axis=0)
        np.testing.assert_allclose(corrected, raw / (1.0 + gains), rtol=0, atol=1e-6)
        assert np.max(np.abs(raw - corrected)) > 2e-5           # the correction shows at these strokes
    finally:
        restarted.close()


def test_loading_the_accepted_configuration_swaps_the_daq_without_moving_the_box(calibrated, tmp_path):
    worker, result = calibrated
    other = virtual_worker(tmp_path, _config())
    try:
        run_ticks(other, 200)
        pose = np.array(other.daq.box.pose)
        assert other._load_config({"config": _accepted(worker, result)}) == {"loaded": True}
        assert isinstance(other.runner.daq, GainCorrectedDaq)
        run_ticks(other, 500)
        np.testing.assert_allclose(other.daq.box.pose, pose, rtol=0, atol=1e-7)   # LVDT noise: 1.5 µm
    finally:
        other.close()


def test_accepting_clears_the_pending_result_only_for_its_own_section(calibrated, tmp_path):
    worker, result = calibrated
    other = virtual_worker(tmp_path, _config())
    try:
        other.calibration = result
        lengths_only = _accepted(other, result)
        lengths_only["calibration"] = {"initial_lengths_m": result["calibration_after"]["initial_lengths_m"]}
        other._load_config({"config": lengths_only})
        assert other._calibration_status({})["state"] == "pending"
        other._load_config({"config": _accepted(other, result)})
        assert other._calibration_status({}) == {"state": "none"}
    finally:
        other.close()


@pytest.mark.parametrize("section, message", [
    ({"lvdt_gains": [0.06, 0, 0, 0, 0, 0]}, "within"),
    ({"lvdt_gains": [float("nan"), 0, 0, 0, 0, 0]}, "finite"),
    ({"base_pins_m": "far"}, "from the"),
])
def test_a_bad_calibration_section_is_refused_and_nothing_changes(calibrated, section, message):
    worker, result = calibrated
    document = _accepted(worker, result)
    if section.get("base_pins_m") == "far":
        section = {"base_pins_m": (np.array(result["calibration_after"]["base_pins_m"]) + [0.02, 0, 0]).tolist()}
    document["calibration"] = {**document["calibration"], **section}
    runner, daq = worker.runner, worker.runner.daq
    with pytest.raises(ValueError, match=message):
        worker._load_config({"config": document})
    assert worker.runner is runner and worker.runner.daq is daq
    assert worker._calibration_status({})["state"] == "pending"


def _instrument_csv(worker: Worker, record: dict, rows_per_stop: int = 20) -> str:
    """What the simulated box's misaligned, biased instrument reads at each stop."""
    box = worker.daq.box
    truth = Kinematics(box.true_geometry)
    rng = np.random.default_rng(7)
    lines = ["stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad"]
    for entry in record["stops"]:
        pistons = np.array(entry["strokes_m"]) / (1.0 + box.errors.lvdt_gains)
        seen = box.errors.to_instrument(truth.forward(pistons, guess=np.zeros(6))) + box.errors.bias
        for _ in range(rows_per_stop):
            noisy = seen + rng.normal(0.0, 1e-6, 6) * np.array([1, 1, 1, 1e-2, 1e-2, 1e-2])
            lines.append(",".join([str(entry["stop"]), *(f"{v:.12e}" for v in noisy)]))
    return "\n".join(lines) + "\n"


def test_the_full_method_with_an_imported_instrument(tmp_path):
    w = virtual_worker(tmp_path, _config())
    try:
        w._calibrate({**FULL, "instrument": "import", "samples": 20})
        _run_plan(w)
        record = w._calibration_status({})
        assert record["state"] == "awaiting-import" and record["method"] == "full"
        assert [e["stop"] for e in record["stops"]] == list(range(FULL["poses"]))
        text = _instrument_csv(w, record)
        spoiled = "\n".join(line for line in text.splitlines() if not line.startswith("3,"))
        with pytest.raises(ValueError, match="stop"):
            w._calibration_import({"csv": spoiled})
        assert w._calibration_status({}) == record and w.plan is None
        assert w._calibration_import({"csv": text})["started"] == "calibrate"
        _run_plan(w)
        result = w._calibration_status({})
        assert result["state"] == "pending" and result["instrument"] == "import", w.fault_reason
        assert result["verification"] is None           # the instrument is not live: verify after accepting
        gains = [(p["true"], p["identified"]) for p in result["parameters"] if p["name"].startswith("lvdt_gain_")]
        true, found = np.array(gains).T
        assert _rms(found - true) < 0.5 * _rms(true)
        assert set(result["calibration_after"]) == {"initial_lengths_m", "base_pins_m", "platform_pins_m",
                                                    "lvdt_gains"}
    finally:
        w.close()


def test_an_identification_that_fails_its_checks_holds_and_leaves_nothing_pending(tmp_path, monkeypatch):
    def refuse(*args, **kwargs):
        raise CalibrationError("the gauge-fixed Jacobian has rank 40 of 48")

    monkeypatch.setattr("control_worker.calibration.plan.identify", refuse)
    w = virtual_worker(tmp_path, _config())
    try:
        w._calibrate({**FULL, "poses": 9, "samples": 5, "verification": None})
        _run_plan(w)
        assert w._calibration_status({}) == {"state": "none"}
        assert w.runner.activity is None and w._computing is None and not w.fault
        held = w.runner.target_strokes.copy()
        run_ticks(w, 200)
        np.testing.assert_array_equal(w.runner.target_strokes, held)
    finally:
        w.close()


# ---- the limits apply ------------------------------------------------------------------------------
def _narrow(half_m: float) -> WorkerConfig:
    """The preset's limits with the Cartesian translation band cut to ±``half_m``."""
    limits = LimitSettings.for_preset("fifth-scale-left")
    band = BandSettings.symmetric([half_m] * 3 + list(limits.displacement.upper[3:]))
    return _config(limits=limits.model_copy(update={"displacement": band}))


def test_the_designed_poses_keep_within_narrower_limits(tmp_path):
    w = virtual_worker(tmp_path, _narrow(0.015))
    try:
        w._calibrate({**FULL, "samples": 10, "verification": None})
        _run_plan(w)
        result = w._calibration_status({})
        assert result["state"] == "pending", w.fault_reason
        poses = np.array(result["identification_poses"])
        assert np.max(np.abs(poses[:, :3])) <= 0.015
        assert np.max(np.abs(poses[:, :3])) > 0.010              # the band is used, not avoided
    finally:
        w.close()


def test_a_verification_beyond_the_limits_is_refused_before_motion(tmp_path):
    """The single-axis verification moves 20 mm in x: beyond a ±15 mm band."""
    w = virtual_worker(tmp_path, _narrow(0.015))
    try:
        with pytest.raises(LimitViolation):
            w._calibrate(FULL)
        assert w.plan is None and w.runner.step_count == 0
    finally:
        w.close()


def test_limits_that_leave_no_poses_end_the_plan_before_motion(tmp_path):
    w = virtual_worker(tmp_path, _narrow(0.001))
    try:
        w._calibrate({**FULL, "verification": None})
        _run_plan(w)
        assert w._calibration_status({}) == {"state": "none"}
        assert w.runner.step_count == 0 and not w.fault
    finally:
        w.close()


def test_cancel_while_the_design_computes_drops_its_result(tmp_path):
    w = virtual_worker(tmp_path, _config())
    try:
        w._calibrate({**FULL, "verification": None})
        computing = w._computing
        assert computing is not None and w.phase == "hold"
        w._cancel({})
        assert w.plan is None and w._computing is None
        concurrent.futures.wait([computing], timeout=120)
        assert computing.done()
        run_ticks(w, 200)
        assert w.plan is None and w.runner.step_count == 0
        assert w._calibration_status({}) == {"state": "none"}
    finally:
        w.close()


def test_the_six_length_plan_on_the_same_box_stays_far_from_the_full_method(calibrated, tmp_path):
    """Pins, gains and the instrument frame are beyond the report's method: its own
    verification shows it (with only length errors it reaches the target:
    tests/control_worker/test_full_calibration.py has that control case)."""
    _, full_result = calibrated
    w = virtual_worker(tmp_path, _config())
    try:
        w._calibrate({"paths_m": (0.4 * default_paths(preset("fifth-scale-left"))).tolist(), "samples": 100,
                      "step": FULL["step"], "verification": FULL["verification"]})
        _run_plan(w)
        result = w._calibration_status({})
        assert result["state"] == "pending" and result["method"] == "lengths", w.fault_reason
        six = np.array(result["verification"]["verification_percent_full_stroke_after"])
        best = np.array(full_result["verification"]["verification_percent_full_stroke_after"])
        assert np.max(six) > 2.0 * TARGET_PERCENT and np.max(six) > 3.0 * np.max(best), (six, best)
    finally:
        w.close()
