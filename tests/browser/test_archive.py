"""The archive page: a run's steps listed (numbered in the run) and plotted, its events with their
values, its continuous data plotted, and its CSV and JSON downloaded from the page."""

from __future__ import annotations

import csv
import json
import time

import pytest

from box_motion import recorded_run

pytestmark = pytest.mark.browser
WAIT_MS = 20_000
TARGETS_X_M = (0.4e-3, 0.8e-3, 0.0)


@pytest.fixture(scope="module")
def finished_run(server):
    """A closed run of three displacement steps in x; its id."""
    with server.client("admin") as admin:
        run_id = recorded_run(admin, TARGETS_X_M, {"specimen_name": "archive test", "specimen_notes": "browser"},
                              "test_archive")
        # the continuous archive writes in chunks, behind the steps: wait for the run's samples
        deadline = time.monotonic() + 30
        while len(admin.get(f"/api/runs/{run_id}/samples", params={"max_points": 1000}).json()["rows"]) <= 100:
            assert time.monotonic() < deadline, "the run's continuous data was not archived"
            time.sleep(0.3)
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
        assert float(row["Command Dx [m]"]) == pytest.approx(x, abs=1e-12)
        assert abs(float(row["Dx [m]"]) - x) < 0.05e-3          # measured within 0.05 mm of the target

    with page.expect_download() as download:
        page.click("#archive-download-json")
    assert download.value.suggested_filename == f"run-{finished_run}.json"
    saved = tmp_path / "run.json"
    download.value.save_as(saved)
    exported = json.loads(saved.read_text())
    assert exported["run"]["id"] == finished_run and exported["run"]["specimen_name"] == "archive test"
    assert len(exported["steps"]) == len(TARGETS_X_M)


def test_the_notebook_numbers_steps_says_values_and_plots_and_exports_the_continuous_data(page_as, finished_run,
                                                                                         tmp_path):
    page = page_as("viewer", "#/archive")
    page.click(f"button.open-run[data-run='{finished_run}']")
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({len(TARGETS_X_M)})", timeout=WAIT_MS)
    numbers = page.locator("#archive-steps tbody tr td:first-child").all_inner_texts()
    assert numbers == [str(k) for k in range(1, len(TARGETS_X_M) + 1)]          # the run's own counter
    # the event of the second step says where x goes, and by how much
    message = "admin: step x → 0.800 mm (+0.400), others stay"
    page.wait_for_selector(f"ol.event-log li:has-text('{message}')", timeout=WAIT_MS)
    # the continuous data of the whole run, plotted in lab units
    page.wait_for_selector(".archive-samples[data-window='run'] #archive-samples[data-points]", timeout=WAIT_MS)
    assert int(page.get_attribute("#archive-samples", "data-points")) > 100
    assert "x (mm)" in page.inner_text("#archive-samples")
    # one step's window: fewer rows, and the window's CSV downloaded with units in its header
    page.select_option("#archive-window", "step-2")
    page.wait_for_selector(".archive-samples[data-window='step-2'] #archive-samples[data-points]", timeout=WAIT_MS)
    with page.expect_download() as download:
        page.click("#archive-samples-csv")
    assert download.value.suggested_filename == f"run-{finished_run}-samples-step-2.csv"
    saved = tmp_path / "samples.csv"
    download.value.save_as(saved)
    with saved.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:2] == ["time [s]", "phase"] and "measured_displacement.x [m]" in rows[0]
    x = [float(r[rows[0].index("measured_displacement.x [m]")]) for r in rows[1:]]
    assert len(x) > 20 and max(x) == pytest.approx(0.8e-3, abs=0.05e-3)      # the step from 0.4 to 0.8 mm


# ---- a station run: every box's steps and data, one box's by the filter -------------------------
INJECTED_SEQ = 10**12        # journal seqs no worker of the served box reaches


@pytest.fixture(scope="module")
def station_run(server, finished_run):
    """A closed run holding two boxes' steps and continuous data: the finished run's steps and
    samples stored as box A's and box B's (B's displacements doubled), each step of the two
    boxes one station step; its id."""
    from backend.db.session import make_engine, make_sessionmaker
    from backend.services import samples, steps

    with server.client("admin") as admin:
        admin.post("/api/control/claim")
        run = admin.post("/api/runs", json={"specimen_name": "station archive test"})
        assert run.status_code == 201, run.text
        run_id = run.json()["id"]
        admin.post("/api/runs/stop", json={"exit_status": "success"})
        admin.post("/api/control/release")
        records = [s["record"] for s in admin.get(f"/api/runs/{finished_run}/export.json").json()["steps"]]
    engine = make_engine(f"sqlite:///{server.data_dir / 'lbcb-om.sqlite3'}")
    with make_sessionmaker(engine)() as session:
        for k, record in enumerate(records, start=1):
            for box in ("A", "B"):
                entry = {"seq": INJECTED_SEQ + k, "record": {**record, "station_step": k}}
                assert steps.store_journal_entry(session, run_id, entry, box=box)
        window = samples.query(session, finished_run, 0, 1e12, max_points=100_000, method="stride")
        x = window.columns.index("measured_displacement.x")
        doubled = window.rows.copy()
        doubled[:, x] *= 2
        for box, rows in (("A", window.rows), ("B", doubled)):
            samples.append_chunk(session, run_id, rows[0, 0], rows[-1, 0], window.columns, rows, box=box)
    engine.dispose()
    return run_id


def test_a_station_runs_boxes_are_shown_together_or_one_by_the_box_filter(page_as, finished_run, station_run,
                                                                          tmp_path):
    page = page_as("viewer", "#/archive")
    page.click(f"button.open-run[data-run='{finished_run}']")
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({len(TARGETS_X_M)})", timeout=WAIT_MS)
    assert page.locator("#archive-box-filter").is_hidden()                  # one box: no filter, no box column
    assert page.locator("#archive-steps td.step-box").count() == 0

    page.click(f"button.open-run[data-run='{station_run}']")
    page.wait_for_selector("#archive-box-filter:not([hidden])", timeout=WAIT_MS)
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({2 * len(TARGETS_X_M)})", timeout=WAIT_MS)
    assert page.locator("#archive-steps td.step-box").all_inner_texts() == ["A", "B"] * len(TARGETS_X_M)
    assert page.get_attribute("#archive-steps tbody tr:nth-child(2) td.step-box", "title") == "station step 1"
    assert page.locator("#archive-box option").all_inner_texts() == ["All", "Box A", "Box B"]
    page.wait_for_selector(".archive-samples[data-box='all'] #archive-samples[data-points]", timeout=WAIT_MS)
    legend = page.inner_text("#archive-samples")
    assert "A x (mm)" in legend and "B x (mm)" in legend

    page.select_option("#archive-box", "B")
    page.wait_for_selector(".archive-samples[data-box='B'] #archive-samples[data-points]", timeout=WAIT_MS)
    page.wait_for_selector(f"#archive-steps tbody tr:nth-child({len(TARGETS_X_M)}):last-child", timeout=WAIT_MS)
    assert page.locator("#archive-steps tbody tr[data-box='B']").count() == len(TARGETS_X_M)
    assert page.locator("#archive-steps tbody tr[data-box='A']").count() == 0
    assert "A x (mm)" not in page.inner_text("#archive-samples")
    page.wait_for_selector(f"#archive-hysteresis[data-points='{len(TARGETS_X_M)}']", timeout=WAIT_MS)
    with page.expect_download() as download:
        page.click("#archive-samples-csv")
    assert download.value.suggested_filename == f"run-{station_run}-samples-run-B.csv"
    saved = tmp_path / "samples-b.csv"
    download.value.save_as(saved)
    with saved.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:2] == ["time [s]", "phase"] and "measured_displacement.x [m]" in rows[0]
    x = [float(r[rows[0].index("measured_displacement.x [m]")]) for r in rows[1:]]
    assert max(x) == pytest.approx(2 * 0.8e-3, abs=0.1e-3)                   # B's doubled displacements

    with page.expect_download() as download:
        page.click("#archive-download-csv")
    saved = tmp_path / "station.csv"
    download.value.save_as(saved)
    with saved.open(newline="") as f:
        exported = list(csv.DictReader(f))
    assert [r["Box"] for r in exported] == ["A", "B"] * len(TARGETS_X_M)     # the export holds every box
    assert [r["Station Step"] for r in exported] == [str(k) for k in range(1, len(TARGETS_X_M) + 1) for _ in "AB"]
