"""The MATLAB (.mat) and HDF5 (.h5) downloads: the archive page's (a run's steps and every
continuous sample) and the hybrid run panel's (a hybrid run's model response), read back with
scipy and h5py."""

from __future__ import annotations

import csv
import io
import time

import h5py
import pytest
import scipy.io

from box_motion import recorded_run

pytestmark = pytest.mark.browser
WAIT_MS = 20_000
TARGETS_X_M = (0.5e-3, 0.0)


@pytest.fixture(scope="module")
def exported_run(server):
    """A closed run of two displacement steps in x, its continuous data archived; its id."""
    with server.client("admin") as admin:
        return recorded_run(admin, TARGETS_X_M, {"specimen_name": "export test"}, "test_archive_exports")


def test_the_mat_and_h5_downloads_hold_the_runs_steps_and_samples(page_as, server, exported_run, tmp_path):
    page = page_as("viewer", "#/archive")
    page.click(f"button.open-run[data-run='{exported_run}']")
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({len(TARGETS_X_M)})", timeout=WAIT_MS)
    assert page.inner_text("#archive-download-mat") == "MATLAB (.mat)"
    assert page.inner_text("#archive-download-h5") == "HDF5 (.h5)"
    page.screenshot(path=str(tmp_path / "archive-exports.png"))

    with page.expect_download() as download:
        page.click("#archive-download-mat")
    assert download.value.suggested_filename == f"run-{exported_run}.mat"
    saved = tmp_path / "run.mat"
    download.value.save_as(saved)
    mat = scipy.io.loadmat(saved, simplify_cells=True)
    assert mat["run"]["id"] == exported_run and mat["run"]["specimen_name"] == "export test"
    assert list(mat["steps"]["Command_Dx"]) == pytest.approx(TARGETS_X_M, abs=1e-12)
    assert mat["units"]["steps"]["Dx"] == "m" and mat["units"]["samples"]["measured_load_Mx"] == "N·m"
    with server.client("viewer") as viewer:                 # every sample of the run, as the CSV has them
        text = viewer.get(f"/api/runs/{exported_run}/samples.csv", params={"max_points": 100_000}).text
    rows = list(csv.reader(io.StringIO(text)))[1:]
    assert len(rows) > 100 and mat["samples"]["time"].shape == (len(rows),)
    assert list(mat["samples"]["time"]) == [float(r[0]) for r in rows]

    with page.expect_download() as download:
        page.click("#archive-download-h5")
    assert download.value.suggested_filename == f"run-{exported_run}.h5"
    download.value.save_as(tmp_path / "run.h5")
    with h5py.File(tmp_path / "run.h5") as f:
        assert f[f"run-{exported_run}/samples/time"].shape == (len(rows),)
        assert f[f"run-{exported_run}/steps/Dx"].attrs["units"] == "m"


HYBRID_STEPS = 50


@pytest.fixture(scope="module")
def hybrid_run(server):
    """A done hybrid run of the sdof-elastic example (all numerical), ``HYBRID_STEPS`` long; its id."""
    with server.client("admin") as admin:
        model = {e["name"]: e["model"] for e in admin.get("/api/hybrid/examples").json()}["sdof-elastic"]
        model["integrator"]["steps"] = HYBRID_STEPS
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "export test"}).status_code == 200
        try:
            created = admin.post("/api/hybrid/runs", json={"model": model})
            assert created.status_code == 201, created.text
            run_id = created.json()["id"]
            assert admin.post(f"/api/hybrid/runs/{run_id}/start").status_code == 200
            deadline = time.monotonic() + 60
            while admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] != "done":
                assert time.monotonic() < deadline, "the hybrid run did not finish"
                time.sleep(0.2)
        finally:
            admin.post("/api/control/release")
    return run_id


def test_the_hybrid_run_panel_downloads_the_model_response(page_as, hybrid_run, tmp_path):
    page = page_as("viewer", "#/hybrid")
    page.click(f"button.hybrid-open-run[data-run='{hybrid_run}']")
    page.wait_for_selector("#hybrid-download-mat:not([disabled])", timeout=WAIT_MS)
    assert page.inner_text("#hybrid-download-h5") == "HDF5 (.h5)"
    page.screenshot(path=str(tmp_path / "hybrid-exports.png"))
    with page.expect_download() as download:
        page.click("#hybrid-download-mat")
    assert download.value.suggested_filename == f"hybrid-run-{hybrid_run}.mat"
    download.value.save_as(tmp_path / "hybrid.mat")
    mat = scipy.io.loadmat(tmp_path / "hybrid.mat", simplify_cells=True)
    assert list(mat["response"]["Step"]) == list(range(1, HYBRID_STEPS + 1))
    assert mat["units"]["response"]["Displacement_x"] == "m" and mat["run"]["status"] == "done"
