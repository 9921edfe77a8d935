"""A run's MATLAB (.mat) and HDF5 (.h5) exports: read back with scipy.io.loadmat and h5py, equal
to what is stored (the steps as the CSV export writes them, the samples as the archive query
gives them: float64 of the stored values, exactly); a station run of two boxes; a hybrid run's
response; bad input; the API routes; and an hour's archive exported with bounded memory."""

from __future__ import annotations

import csv
import io
import json
import math
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from database_choice import copy_of
from backend import export_bench
from backend.hybrid.coordinator import build_simulation, run as run_simulation
from backend.hybrid.model_file import load_model, parse_model
from backend.services import hybrid_archive, runs, samples, steps, users
from backend.services.export import ExportError, MatSizeError, export_file, mat5
from backend.services.export.tables import identifier
from storage_fixtures import journal_entry, migrated, open_session

COLUMNS = ["time", "phase", "stroke.X1", "force.X1", "measured_load.Mx"]
HOUR_ROWS = 3_600_000
HOUR_MEMORY_LIMIT_MB = 150.0      # a sixth of the data (3.6 M × 32 × 8 B = 922 MB); measured 48 MB, 134 MB once


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    """A migrated database with its admin (SQLite, or PostgreSQL in that run of the suite)."""
    url = migrated(tmp_path_factory.mktemp("exports-db") / "template.sqlite3")
    session, engine = open_session(url)
    with session:
        users.ensure_first_admin(session, ADMIN_PASSWORD)
    engine.dispose()
    return url


@pytest.fixture
def session(template, tmp_path):
    session, engine = open_session(copy_of(template, tmp_path / "db.sqlite3"))
    yield session
    session.close()
    engine.dispose()


def _admin(session):
    return users.get_by_username(session, "admin")


def _append(session, run_id: int, box: str, chunks: int, rows_per_chunk: int = 50, offset: float = 0.0) -> None:
    """Box ``box``'s samples at 100 Hz in ``chunks`` chunks, float32 as the archive stores them."""
    for k in range(chunks):
        time = k * rows_per_chunk * 0.01 + np.arange(rows_per_chunk) * 0.01
        rows = np.c_[time, np.full(rows_per_chunk, 3.0), 1e-3 * np.sin(time + offset),
                     1e3 * np.cos(time + offset), 1e2 * np.sin(2 * time)]
        samples.append_chunk(session, run_id, float(time[0]), float(time[-1]), COLUMNS, rows, box=box)


def _one_box_run(session):
    run = runs.start_run(session, _admin(session), {"rate_hz": 1000, "name": "conf·ig"},
                         specimen_name="beam B-2 (N·m)", specimen_notes="exports")
    for seq in (1, 2, 3):
        steps.store_journal_entry(session, run.id, journal_entry(seq, kind="mixed-step" if seq == 2 else "step"))
    _append(session, run.id, "A", chunks=4)
    return run


def _csv_steps(session, run_id: int) -> tuple[list[str], list[list[str]]]:
    rows = list(csv.reader(io.StringIO(steps.export_csv(session, run_id))))
    return rows[0], rows[1:]


def _number(text: str) -> float:
    return math.nan if text == "" else float(text)


def _check_steps(found: dict, units: dict, header: list[str], rows: list[list[str]]) -> None:
    """``found`` (field → column) holds the CSV's columns, named as identifiers, equal to its values."""
    fields = [identifier(h.split(" [")[0]) for h in header]
    assert list(found) == fields
    for i, (h, field) in enumerate(zip(header, fields, strict=True)):
        values = np.asarray(found[field]).reshape(-1)
        if field == "Box":
            assert [str(v) for v in values] == [r[i] for r in rows]
            continue
        expected = np.array([_number(r[i]) for r in rows])
        np.testing.assert_array_equal(values.astype(np.float64), expected, err_msg=h)
        assert _text(units[field]) == (h[h.index("[") + 1:-1] if "[" in h else "")


def _loadmat(path: Path) -> dict:
    return scipy.io.loadmat(path, simplify_cells=True)


def _text(value) -> str:
    """A char array as loaded (an empty one loads from a .mat as an empty array, not "")."""
    if isinstance(value, bytes):
        return value.decode()
    return value if isinstance(value, str) else ""


def test_a_runs_mat_file_holds_its_steps_samples_units_and_metadata(session, tmp_path):
    run = _one_box_run(session)
    summary = export_file(session, run.id, "mat", tmp_path / "run.mat")
    assert (summary.steps, summary.samples) == (3, 200) and summary.bytes == (tmp_path / "run.mat").stat().st_size
    mat = _loadmat(tmp_path / "run.mat")
    header, rows = _csv_steps(session, run.id)
    _check_steps(mat["steps"], mat["units"]["steps"], header, rows)
    window = samples.query(session, run.id, 0, 1e9, max_points=10_000)
    assert window.decimation == "none"
    assert list(mat["samples"]) == ["time", "phase", "stroke_X1", "force_X1", "measured_load_Mx"]
    for j, name in enumerate(mat["samples"]):
        np.testing.assert_array_equal(mat["samples"][name], window.rows[:, j])
    assert {name: _text(unit) for name, unit in mat["units"]["samples"].items()} == {
        "time": "s", "phase": "", "stroke_X1": "m", "force_X1": "N", "measured_load_Mx": "N·m"}
    meta = mat["run"]
    assert meta["id"] == run.id and meta["specimen_name"] == "beam B-2 (N·m)" and meta["operator"] == "admin"
    assert json.loads(meta["configuration"]) == {"rate_hz": 1000, "name": "conf·ig"}
    assert meta["started_at"] == run.started_at.isoformat() and _text(meta["stopped_at"]) == ""
    assert meta["station"] == run.station and meta["boxes"] == "A"


def test_a_runs_h5_file_holds_its_steps_samples_units_and_metadata(session, tmp_path):
    run = _one_box_run(session)
    summary = export_file(session, run.id, "h5", tmp_path / "run.h5")
    assert (summary.steps, summary.samples) == (3, 200)
    header, rows = _csv_steps(session, run.id)
    window = samples.query(session, run.id, 0, 1e9, max_points=10_000)
    with h5py.File(tmp_path / "run.h5") as f:
        group = f[f"run-{run.id}"]
        assert group.attrs["specimen_name"] == "beam B-2 (N·m)" and group.attrs["id"] == run.id
        assert group.attrs["station"] == run.station
        assert json.loads(group.attrs["configuration"]) == run.configuration
        fields = [identifier(h.split(" [")[0]) for h in header]
        found = {name: group["steps"][name][()] for name in fields}
        units = {name: group["steps"][name].attrs["units"] for name in fields}
        _check_steps(found, units, header, rows)
        assert group["steps/Command_Dx"].attrs["label"] == "Command Dx"
        for j, name in enumerate(["time", "phase", "stroke_X1", "force_X1", "measured_load_Mx"]):
            dataset = group["samples"][name]
            np.testing.assert_array_equal(dataset[()], window.rows[:, j])
            assert dataset.compression == "gzip" and dataset.maxshape == (None,) and dataset.chunks
        assert group["samples/measured_load_Mx"].attrs["units"] == "N·m"


def _station_run(session):
    run = runs.start_run(session, _admin(session), {}, specimen_name="two-box frame")
    for seq, box, station_step in ((1, "A", 1), (1, "B", 1), (2, "A", 2), (2, "B", 2), (3, "A", None)):
        entry = journal_entry(seq)
        if station_step is not None:
            entry["record"]["station_step"] = station_step
        steps.store_journal_entry(session, run.id, entry, box=box)
    _append(session, run.id, "A", chunks=3)
    _append(session, run.id, "B", chunks=2, rows_per_chunk=60, offset=1.0)      # its own chunking, shorter
    return run


def test_a_station_runs_exports_hold_both_boxes(session, tmp_path):
    run = _station_run(session)
    header, rows = _csv_steps(session, run.id)
    assert header[-2:] == ["Box", "Station Step"]

    export_file(session, run.id, "mat", tmp_path / "run.mat")
    mat = _loadmat(tmp_path / "run.mat")
    _check_steps(mat["steps"], mat["units"]["steps"], header, rows)
    assert list(mat["steps"]["Box"]) == ["A", "B", "A", "B", "A"]
    joined = samples.query(session, run.id, 0, 1e9, max_points=10_000)        # the CSV's combined columns
    assert joined.columns[:3] == ["time", "A.phase", "A.stroke.X1"]
    assert list(mat["samples"]) == [identifier(c) for c in joined.columns]
    assert "B_measured_load_Mx" in mat["samples"] and mat["units"]["samples"]["B_stroke_X1"] == "m"
    for j, name in enumerate(mat["samples"]):
        np.testing.assert_array_equal(mat["samples"][name], joined.rows[:, j])     # NaN where B has none
    assert np.isnan(mat["samples"]["B_stroke_X1"][-1]) and mat["run"]["boxes"] == "A,B"

    summary = export_file(session, run.id, "h5", tmp_path / "run.h5")
    assert summary.samples == 150 + 120
    with h5py.File(tmp_path / "run.h5") as f:
        group = f[f"run-{run.id}"]
        assert [b.decode() for b in group["steps/Box"][()]] == ["A", "B", "A", "B", "A"]
        np.testing.assert_array_equal(group["steps/Station_Step"][()], [1, 1, 2, 2, math.nan])
        assert sorted(group["samples"]) == ["A", "B"]
        for box in ("A", "B"):
            window = samples.query(session, run.id, 0, 1e9, max_points=10_000, box=box)
            for j, column in enumerate(window.columns):
                np.testing.assert_array_equal(group["samples"][box][identifier(column)][()], window.rows[:, j])


def _hybrid_run(session, steps_taken: int = 40):
    """A committed hybrid run of the sdof-elastic example on a numerical RC pier, ``steps_taken`` steps."""
    document = load_model(hybrid_archive.EXAMPLES_DIR / "hybrid" / "sdof-elastic" / "model.json").model_dump(
        mode="json")
    document["integrator"]["steps"] = steps_taken
    document["stiffness"] = [[0.0]]
    document["substructures"] = [{"name": "pier", "kind": "numerical", "dofs": ["x"],
                                  "specimen": {"kind": "rc-pier", "params": {}},
                                  "mapping": {"transform": {"x": [1.0]}, "displacement_scale": 0.2,
                                              "force_scale": 25.0}}]
    model = parse_model(document)
    hybrid = hybrid_archive.create_run(session, _admin(session), model)
    records = [record.to_dict() for record in run_simulation(build_simulation(model))]
    for record in records:
        hybrid_archive.commit_step(session, hybrid.id, record, {"index": record["index"]})
    return hybrid, records


def test_a_hybrid_runs_response_in_both_formats(session, tmp_path):
    hybrid, records = _hybrid_run(session)
    summary = export_file(session, hybrid.id, "mat", tmp_path / "hybrid.mat", hybrid=True)
    assert summary.steps == len(records) == 40
    mat = _loadmat(tmp_path / "hybrid.mat")
    response = mat["response"]
    expected = {"Time": [r["time_s"] for r in records], "Step": [r["index"] for r in records],
                "Displacement_x": [r["displacement"][0] for r in records],
                "Restoring_Force_x": [r["restoring_force"][0] for r in records],
                "Ground_Acceleration_1": [r["ground_acceleration"][0] for r in records],
                "pier_Measured_Dx": [r["substructures"]["pier"]["measured"][0] for r in records],
                "pier_Load_Fx": [r["substructures"]["pier"]["loads"][0] for r in records]}
    for name, values in expected.items():
        np.testing.assert_array_equal(response[name], values, err_msg=name)
    assert mat["units"]["response"]["Velocity_x"] == "m/s" and mat["units"]["response"]["pier_Load_Mx"] == "N·m"
    assert not any(name.startswith("Indicator") for name in response)           # ramp-hold: none
    assert mat["run"]["name"] == hybrid.name and json.loads(mat["run"]["model"])["dofs"] == ["x"]

    export_file(session, hybrid.id, "h5", tmp_path / "hybrid.h5", hybrid=True)
    with h5py.File(tmp_path / "hybrid.h5") as f:
        group = f[f"hybrid-run-{hybrid.id}"]
        assert group.attrs["steps"] == 40
        for name, values in expected.items():
            np.testing.assert_array_equal(group["response"][name][()], values, err_msg=name)
        assert group["response/Acceleration_x"].attrs["units"] == "m/s²"

    export_file(session, hybrid.id, "csv", tmp_path / "hybrid.csv", hybrid=True)
    rows = list(csv.DictReader((tmp_path / "hybrid.csv").open()))
    assert [float(r["Displacement x [m]"]) for r in rows] == expected["Displacement_x"]
    export_file(session, hybrid.id, "json", tmp_path / "hybrid.json", hybrid=True)
    assert json.loads((tmp_path / "hybrid.json").read_text())["steps"] == records


def test_a_continuous_hybrid_runs_indicators_are_exported(session, tmp_path):
    model = load_model(hybrid_archive.EXAMPLES_DIR / "hybrid" / "sdof-damper-experimental" / "model.json")
    assert model.continuous is not None
    hybrid = hybrid_archive.create_run(session, _admin(session), model)
    for index, ratio in ((1, None), (2, 0.25)):           # the energy ratio is given from check_after_s on
        record = {"index": index, "time_s": index * model.integrator.dt_s, "displacement": [1e-3 * index],
                  "velocity": [0.0], "acceleration": [0.0], "restoring_force": [5.0], "ground_acceleration": [0.1],
                  "indicators": {"tracking_error_m": 2e-5 * index, "tracking_error_rad": 0.0,
                                 "load_error_ratio": 0.01, "energy_error_j": 0.5, "input_energy_j": 2.0,
                                 "energy_error_ratio": ratio}}
        hybrid_archive.commit_step(session, hybrid.id, record, {"index": index})
    export_file(session, hybrid.id, "mat", tmp_path / "c.mat", hybrid=True)
    response = _loadmat(tmp_path / "c.mat")["response"]
    np.testing.assert_array_equal(response["Indicator_tracking_error_m"], [2e-5, 4e-5])
    np.testing.assert_array_equal(response["Indicator_energy_error_ratio"], [math.nan, 0.25])
    substructure = model.substructures[0].name
    assert np.isnan(response[identifier(f"{substructure} Measured Dx")]).all()     # not in these records


def test_bad_input_is_refused_and_leaves_nothing(session, tmp_path):
    run = _one_box_run(session)
    with pytest.raises(runs.RunNotFound):
        export_file(session, run.id + 99, "mat", tmp_path / "x.mat")
    with pytest.raises(hybrid_archive.HybridRunNotFound):
        export_file(session, 99, "h5", tmp_path / "x.h5", hybrid=True)
    with pytest.raises(ExportError, match="format 'xlsx'"):
        export_file(session, run.id, "xlsx", tmp_path / "x.xlsx")
    (tmp_path / "kept.mat").write_text("mine")
    with pytest.raises(ExportError, match="exists"):
        export_file(session, run.id, "mat", tmp_path / "kept.mat")
    assert (tmp_path / "kept.mat").read_text() == "mine"
    export_file(session, run.id, "mat", tmp_path / "kept.mat", overwrite=True)
    assert _loadmat(tmp_path / "kept.mat")["run"]["id"] == run.id
    with pytest.raises(ExportError, match="not a folder"):
        export_file(session, run.id, "h5", tmp_path / "missing" / "x.h5")

    def interrupt():
        raise KeyboardInterrupt
    for fmt in ("mat", "h5"):
        with pytest.raises(KeyboardInterrupt):
            export_file(session, run.id, fmt, tmp_path / f"cut.{fmt}", on_chunk=interrupt)
    left = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("db.sqlite3"))
    assert left == ["kept.mat"]                     # no partial file, no spool folder


def test_a_mat_variable_over_two_gib_is_refused_before_anything_is_written(tmp_path):
    huge = mat5.double_column(tmp_path / "absent", rows=2**28)                    # 2 GiB of doubles
    out = io.BytesIO()
    with pytest.raises(MatSizeError, match="'samples' would take 2.00 GiB.*at most 2 GiB"):
        mat5.write(out, {"samples": mat5.Struct({"time": huge})}, "test")
    assert out.getvalue() == b""
    mat5.check_size("samples", mat5.Struct({"time": mat5.double_column(tmp_path / "absent", rows=2**28 - 64)}))


def test_column_names_become_matlab_identifiers():
    assert [identifier(n) for n in ("Time", "Correction Step", "A.stroke.X1", "Load Cell Z3", "3rd", "Dx")] == [
        "Time", "Correction_Step", "A_stroke_X1", "Load_Cell_Z3", "x3rd", "Dx"]
    with pytest.raises(ExportError, match="longer than"):
        identifier("x" * 64)


def test_the_api_serves_both_files_to_a_viewer(tmp_path):
    with app_without_worker(tmp_path / "data") as http:
        token = http.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD}).json()["token"]
        admin = {"Authorization": f"Bearer {token}"}
        assert http.post("/api/users", headers=admin, json={"username": "viewer1", "password": "viewer-password-1",
                                                            "role": "viewer"}).status_code == 201
        viewer_token = http.post("/api/auth/login", json={"username": "viewer1",
                                                          "password": "viewer-password-1"}).json()["token"]
        http.cookies.clear()
        viewer = {"Authorization": f"Bearer {viewer_token}"}
        with http.app.state.sessionmaker() as session:
            run = _one_box_run(session)
            hybrid, _ = _hybrid_run(session, steps_taken=5)
        response = http.get(f"/api/runs/{run.id}/export.mat", headers=viewer)
        assert response.status_code == 200, response.text
        assert response.headers["content-disposition"] == f'attachment; filename="run-{run.id}.mat"'
        (tmp_path / "api.mat").write_bytes(response.content)
        assert _loadmat(tmp_path / "api.mat")["samples"]["time"].shape == (200,)
        response = http.get(f"/api/runs/{run.id}/export.h5", headers=viewer)
        assert response.status_code == 200 and response.headers["content-type"] == "application/x-hdf5"
        (tmp_path / "api.h5").write_bytes(response.content)
        with h5py.File(tmp_path / "api.h5") as f:
            assert f[f"run-{run.id}/steps/Time"].shape == (3,)
        response = http.get(f"/api/hybrid/runs/{hybrid.id}/export.mat", headers=viewer)
        assert response.status_code == 200
        assert response.headers["content-disposition"] == f'attachment; filename="hybrid-run-{hybrid.id}.mat"'
        assert http.get(f"/api/hybrid/runs/{hybrid.id}/export.h5", headers=viewer).status_code == 200
        assert http.get(f"/api/runs/{run.id + 99}/export.mat", headers=viewer).status_code == 404
        assert http.get(f"/api/hybrid/runs/{hybrid.id + 99}/export.h5", headers=viewer).status_code == 404
        assert http.get(f"/api/runs/{run.id}/export.h5").status_code == 401
        data_dir = tmp_path / "data"
        assert not [p for p in data_dir.iterdir() if p.name.startswith(".export-")]    # each file deleted once sent


# ---- an hour of the archive ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def hour_export(tmp_path_factory):
    """An hour of the default archive signals at 1 kHz (3.6 M rows of 32 columns, 3600 chunks
    appended as the archive does), exported to both formats by a process of its own
    (the ``export`` benchmark's); the folder and the figures."""
    folder = tmp_path_factory.mktemp("hour")
    url, run_id = export_bench.make_hour_run(folder / "hour.sqlite3")
    yield folder, export_bench.measure_export(url, run_id, folder)
    shutil.rmtree(folder, ignore_errors=True)


# Both hour tests run in make test's serial step (the timing marker): the hour (~30 s made and
# exported alone, ~90 s beside two other test workers) is measured on a quiet machine, and
# it is a SQLite file of its own whatever the pass, so it runs once.
@pytest.mark.sqlite_only
@pytest.mark.timing
def test_an_hours_archive_is_exported_whole_with_bounded_memory(hour_export):
    folder, figures = hour_export
    for fmt in ("mat", "h5"):
        assert figures[fmt]["samples"] == HOUR_ROWS
    growth = figures["peak_rss_mb"] - figures["rss_before_mb"]
    assert growth < HOUR_MEMORY_LIMIT_MB, figures
    assert figures["mat"]["bytes"] > HOUR_ROWS * 32 * 8                      # every double is in it
    shapes = {name: shape for name, shape, _ in scipy.io.whosmat(folder / "hour.mat")}
    assert shapes["samples"] == (1, 1)
    with h5py.File(folder / "hour.h5") as f:
        samples_group = f["run-1/samples"]
        assert len(samples_group) == 32 and samples_group["time"].shape == (HOUR_ROWS,)
        # float32 offsets from each chunk's start: better than 1 µs
        np.testing.assert_allclose(samples_group["time"][-3:], [3599.997, 3599.998, 3599.999], rtol=0, atol=1e-6)


@pytest.mark.timing
def test_an_hours_archive_is_exported_in_under_a_minute_each(hour_export):
    _, figures = hour_export
    assert figures["mat"]["wall_s"] < 60.0 and figures["h5"]["wall_s"] < 60.0, figures
