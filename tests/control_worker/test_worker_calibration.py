"""The calibration plan inside the worker, on the virtual clock."""

from __future__ import annotations

import time

import numpy as np
import pytest

from control_worker.calibration.sensitivity import default_paths
from control_worker.geometry import preset
from control_worker.limits import LimitViolation
from control_worker.simulation.config import SimulatedBoxConfig
from control_worker.worker.config import WorkerConfig
from control_worker.worker.service import CommandError, Worker
from worker_harness import run_ticks, virtual_worker

LENGTH_ERRORS_M = (0.8e-3, -0.5e-3, 0.3e-3, -0.6e-3, 0.4e-3, -0.2e-3)
# Table 4.1 at 40 %: the full paths reach 49 mm in x, beyond the preset's tight 25.4 mm band
PATHS_M = (0.4 * default_paths(preset("fifth-scale-left"))).tolist()
FAST = {"paths_m": PATHS_M, "samples": 20, "max_iterations": 2,
        "step": {"ramp_time_s": 0.3, "hold_time_s": 0.05}}


def _config(specimen: str = "none") -> WorkerConfig:
    """The box with length errors, calibrated without a specimen (as a lab would)."""
    return WorkerConfig(heartbeat_timeout_s=0, box=SimulatedBoxConfig(
        initial_length_errors_m=LENGTH_ERRORS_M, specimen={"kind": specimen}))


@pytest.fixture
def worker(tmp_path, request):
    w = virtual_worker(tmp_path, _config(getattr(request, "param", "none")))
    yield w
    w.close()


def _run_plan(worker: Worker, max_ticks: int = 400_000) -> None:
    for _ in range(max_ticks):
        if worker.plan is None:
            return
        assert worker.phase != "idle"
        run_ticks(worker, 1)
    raise AssertionError("the calibration did not end")


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """One calibration run, shared: (worker, its pending result)."""
    path = tmp_path_factory.mktemp("calibrated")
    w = virtual_worker(path, _config())
    assert w._calibrate(FAST)["started"] == "calibrate"
    assert w._status({})["calibration"] == "running"
    _run_plan(w)
    yield w, w._calibration_status({})
    w.close()


def test_the_plan_yields_a_pending_result_that_improves_the_error(calibrated):
    worker, result = calibrated
    assert result["state"] == "pending" and result["method"] == "lengths"
    assert worker._status({})["calibration"] == "pending"
    recovered = np.subtract(result["initial_lengths_after_m"], result["initial_lengths_before_m"])
    # |εU| falls twentyfold; l̄ moves toward the true lengths. The 40 % paths see three
    # length combinations weakly (singular values of the stacked sensitivity 0.14, 0.13
    # and 0.03 of the largest): what is left there, up to ~0.5 mm, is noise the pose
    # errors cannot show, and changes from run to run (0.21-0.53 of the errors' norm for
    # a change of the ramp-hold's settling test alone). The three combinations the paths
    # see well are recovered to 3-10 %.
    assert result["error_norm_after"] < 0.2 * result["error_norm_before"]
    residual = recovered - LENGTH_ERRORS_M
    assert np.linalg.norm(residual) < 0.75 * np.linalg.norm(LENGTH_ERRORS_M)
    singular_values, directions = np.linalg.svd(np.reshape(result["sensitivity"], (-1, 6)))[1:]
    seen = directions[singular_values >= 0.5 * singular_values[0]]
    assert len(seen) == 3
    assert np.linalg.norm(seen @ residual) < 0.2 * np.linalg.norm(seen @ np.asarray(LENGTH_ERRORS_M))
    assert np.shape(result["cartesian_errors_before"]) == np.shape(result["paths_m"]) == (4, 6)
    assert np.shape(result["sensitivity"]) == (4, 6, 6)          # Table 4.2 layout
    # fresh verification before and after (Tables 4.7-4.8), on the held-out poses too
    tables = result["verification"]
    assert np.shape(tables["table_4_7_crosstalk"]["after"]) == (6, 6)
    assert len(tables["verification_poses"]) == len(tables["verification_percent_full_stroke_after"]) == 6
    assert result["calibration_after"] == {"initial_lengths_m": result["initial_lengths_after_m"]}
    np.testing.assert_allclose(result["table_4_6_initial_lengths"]["change_m"], recovered, rtol=0, atol=1e-15)
    # pending: the geometry in use is still the nominal one
    nominal = preset("fifth-scale-left").initial_lengths_m
    np.testing.assert_array_equal(worker.runner.kinematics.geometry.initial_lengths_m, nominal)


def test_every_stop_of_the_six_length_plan_is_journaled(calibrated):
    worker, result = calibrated
    deadline = time.monotonic() + 30.0
    while True:                        # the journal's own thread writes them
        stops = [e["record"]["calibration"] for e in worker.journal.unacknowledged() if "calibration" in e["record"]]
        if len(stops) >= result["stops_journaled"] or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert [s["stop"] for s in stops] == list(range(result["stops_journaled"]))
    per_iteration = 2 * len(PATHS_M) + 1
    for k in range(1, len(result["iteration_history"]) + 1):
        assert [s["phase"] for s in stops].count(f"iteration {k}") == per_iteration
    assert {s["method"] for s in stops} == {"lengths"}


def test_accepting_loads_the_calibrated_geometry(calibrated):
    worker, result = calibrated
    nominal, pending = worker.config.model_dump(mode="json"), worker.calibration
    document = {**nominal, "calibration": {"initial_lengths_m": result["initial_lengths_after_m"]}}
    assert worker._load_config({"config": document}) == {"loaded": True}
    np.testing.assert_array_equal(worker.runner.kinematics.geometry.initial_lengths_m,
                                  result["initial_lengths_after_m"])
    assert worker._calibration_status({}) == {"state": "none"}
    # the module's other tests (in any order) read the nominal box with the result pending
    assert worker._load_config({"config": nominal}) == {"loaded": True}
    worker.calibration = pending


@pytest.mark.parametrize("paths", [None, "beyond-strokes"])
def test_a_path_beyond_the_limits_is_refused_before_motion(worker, paths):
    """Table 4.1 itself (``None``) leaves the Cartesian band; 99 % strokes the 98 % stroke band."""
    before = worker.runner.target_strokes.copy()
    if paths == "beyond-strokes":
        paths = np.diag(worker.runner.kinematics.geometry.stroke_limit_m * 0.99).tolist()
    with pytest.raises(LimitViolation):
        worker._calibrate({**FAST, "paths_m": paths})
    assert worker.plan is None and worker.runner.activity is None
    run_ticks(worker, 50)
    np.testing.assert_array_equal(worker.runner.target_strokes, before)


def test_cancel_holds_and_leaves_nothing_pending(worker):
    worker._calibrate(FAST)
    run_ticks(worker, 300)
    assert worker.runner.activity is not None
    worker._cancel({})
    assert worker.plan is None and worker.runner.activity is None and worker._reading is None
    held = worker.runner.target_strokes.copy()
    run_ticks(worker, 200)
    np.testing.assert_array_equal(worker.runner.target_strokes, held)
    assert worker._calibration_status({}) == {"state": "none"}


@pytest.mark.parametrize("worker", ["rc-pier"], indirect=True)
def test_a_trip_during_the_calibration_holds_and_leaves_nothing_pending(worker):
    """With the RC pier bolted on the paths load Z1 past its rated force: the box holds."""
    worker._calibrate(FAST)
    _run_plan(worker)
    assert worker.runner.limits.latched
    assert worker.runner.activity is None and worker._reading is None
    assert worker._calibration_status({}) == {"state": "none"}


def test_reject_discards_and_a_second_reject_is_refused(worker):
    worker.calibration = {"state": "pending", "initial_lengths_after_m": [1.0] * 6}
    assert worker._calibration_reject({}) == {"state": "none"}
    with pytest.raises(CommandError) as refused:
        worker._calibration_reject({})
    assert refused.value.code == "no-calibration"


def test_a_calibration_section_with_bad_lengths_is_refused_and_nothing_changes(worker):
    document = worker.config.model_dump(mode="json")
    document["calibration"] = {"initial_lengths_m": [0.5, 0.5, 0.5, 0.5, 0.5, -0.1]}
    geometry = worker.runner.kinematics.geometry
    with pytest.raises(ValueError, match="positive"):
        worker._load_config({"config": document})
    assert worker.runner.kinematics.geometry is geometry


# ---- a real instrument: its readings imported as CSV ----------------------------------------------
@pytest.fixture
def awaiting_import(worker):
    worker._calibrate({**FAST, "instrument": "import"})
    _run_plan(worker)
    record = worker._calibration_status({})
    assert record["state"] == "awaiting-import" and len(record["stops"]) == 2 * len(PATHS_M) + 1
    return worker, record


def _instrument_csv(record: dict, rows_per_stop: int = 5) -> str:
    """What an unbiased instrument reads at each stop: the true pose at the stop's strokes."""
    from control_worker.kinematics import Kinematics
    true = Kinematics(preset("fifth-scale-left").with_length_errors(LENGTH_ERRORS_M))
    rng = np.random.default_rng(3)
    lines = ["stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad"]
    for entry in record["stops"]:
        pose = true.forward(np.array(entry["strokes_m"]), guess=np.zeros(6))
        for _ in range(rows_per_stop):
            lines.append(",".join([str(entry["stop"]), *(f"{v:.12e}" for v in pose + rng.normal(0, 1e-6, 6))]))
    return "\n".join(lines) + "\n"


def test_imported_readings_complete_the_calibration(awaiting_import):
    worker, record = awaiting_import
    answer = worker._calibration_import({"csv": _instrument_csv(record)})
    assert answer["state"] == "pending"
    result = worker._calibration_status({})
    assert result["after_is_prediction"] and result["error_norm_after"] < 0.05 * result["error_norm_before"]
    recovered = np.subtract(result["initial_lengths_after_m"], result["initial_lengths_before_m"])
    assert np.linalg.norm(recovered - LENGTH_ERRORS_M) < 0.35 * np.linalg.norm(LENGTH_ERRORS_M)


@pytest.mark.parametrize("spoil, message", [
    (lambda text: text.replace("stop,x_m", "stop,x_mm"), "first line"),
    (lambda text: "\n".join(line for line in text.splitlines() if not line.startswith("3,")), "stop"),
    (lambda text: text + "0,nan,0,0,0,0,0\n", "finite"),
    (lambda text: text + "99,0,0,0,0,0,0\n", "stop 99"),
    (lambda text: text + "1,0,0,zero,0,0,0\n", "six numbers"),
    (lambda text: text + "1,0,0,0\n", "columns"),
])
def test_a_bad_csv_is_refused_and_changes_nothing(awaiting_import, spoil, message):
    worker, record = awaiting_import
    geometry = worker.runner.kinematics.geometry
    with pytest.raises(ValueError, match=message):
        worker._calibration_import({"csv": spoil(_instrument_csv(record))})
    assert worker._calibration_status({}) == record
    assert worker.runner.kinematics.geometry is geometry


def test_an_import_without_a_calibration_waiting_is_refused(worker):
    with pytest.raises(CommandError) as refused:
        worker._calibration_import({"csv": "stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad\n"})
    assert refused.value.code == "no-calibration"
