"""The archive page: a run's steps listed and plotted, and its CSV and JSON downloaded from the page."""

from __future__ import annotations

import csv
import json
import time

import pytest

from box_motion import ready_to_move, step_to

pytestmark = pytest.mark.browser
WAIT_MS = 20_000
TARGETS_X_M = (0.4e-3, 0.8e-3, 0.0)


@pytest.fixture(scope="module")
def finished_run(server):
    """A closed run of three displacement steps in x; its id."""
    with server.client("admin") as admin:
        ready_to_move(admin)
        newest = admin.get("/api/runs", params={"limit": 1}).json()
        if newest and newest[0]["stopped_at"] is None:           # left open by an earlier test
            admin.post("/api/runs/stop", json={"exit_status": "aborted", "reason": "closed by test_archive"})
        run = admin.post("/api/runs", json={"specimen_name": "archive test", "specimen_notes": "browser"})
        assert run.status_code == 201, run.text
        run_id = run.json()["id"]
        try:
            for x in TARGETS_X_M:
                step_to(admin, [x, 0, 0, 0, 0, 0])
            deadline = time.monotonic() + 20
            while admin.get(f"/api/runs/{run_id}/steps", params={"limit": 1}).json()["total"] < len(TARGETS_X_M):
                assert time.monotonic() < deadline, "the steps were not stored"
                time.sleep(0.2)
        finally:
            admin.post("/api/runs/stop", json={"exit_status": "success"})
            admin.post("/api/control/release")
    return run_id


def test_a_runs_steps_are_listed_plotted_and_downloaded(page_as, finished_run, tmp_path):
    page = page_as("viewer", "#/archive")
    page.click(f"button.open-run[data-run='{finished_run}']")
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({len(TARGETS_X_M)})", timeout=WAIT_MS)
    assert page.locator("#archive-steps tbody tr").count() == len(TARGETS_X_M)
    page.wait_for_selector(f"#archive-hysteresis[data-points='{len(TARGETS_X_M)}']", timeout=WAIT_MS)
    page.wait_for_selector(f"#archive-axial[data-points='{len(TARGETS_X_M)}']", timeout=WAIT_MS)

    with page.expect_download() as download:
        page.click("#archive-download-csv")
    assert download.value.suggested_filename == f"run-{finished_run}.csv"
    saved = tmp_path / "run.csv"
    download.value.save_as(saved)
    with saved.open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(TARGETS_X_M)
    for row, x in zip(rows, TARGETS_X_M, strict=True):
        assert float(row["Command Dx"]) == pytest.approx(x, abs=1e-12)
        assert abs(float(row["Dx"]) - x) < 0.05e-3              # measured within 0.05 mm of the target

    with page.expect_download() as download:
        page.click("#archive-download-json")
    assert download.value.suggested_filename == f"run-{finished_run}.json"
    saved = tmp_path / "run.json"
    download.value.save_as(saved)
    exported = json.loads(saved.read_text())
    assert exported["run"]["id"] == finished_run and exported["run"]["specimen_name"] == "archive test"
    assert len(exported["steps"]) == len(TARGETS_X_M)
