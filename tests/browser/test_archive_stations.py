"""The archive page on a lab's shared PostgreSQL database: this station's runs by default, and
the Station filter that shows another station's or every station's, with a station column."""

from __future__ import annotations

import pytest
from alembic import command
from playwright.sync_api import expect

from backend.db.session import alembic_config, make_engine, make_sessionmaker
from backend.services import runs, users
from conftest import page_opener, served
from database_choice import postgres

pytestmark = pytest.mark.browser
WAIT_MS = 20_000


@pytest.fixture(scope="module")
def lab_station():
    """Station bay-1 served on a new PostgreSQL database that already holds a run of bay-2."""
    url = postgres().new_database()
    command.upgrade(alembic_config(url), "head")
    with served("lbcb-browser-lab-", ("--database-url", url, "--station-name", "bay-1")) as instance:
        engine = make_engine(url)
        with make_sessionmaker(engine, "bay-2")() as bay2:
            admin = users.get_by_username(bay2, "admin")           # the lab's accounts are every station's
            other = runs.start_run(bay2, admin, {}, specimen_name="pier at bay-2")
        engine.dispose()
        with instance.client("admin") as client:
            own = client.post("/api/control/claim")
            assert own.status_code == 200, own.text
            mine = client.post("/api/runs", json={"specimen_name": "pier at bay-1"})
            assert mine.status_code == 201, mine.text
            client.post("/api/runs/stop", json={"exit_status": "success"})
            client.post("/api/control/release")
        yield instance, mine.json()["id"], other.id


def test_the_archive_lists_this_stations_runs_and_filters_by_station(browser, lab_station, tmp_path):
    instance, mine, other = lab_station
    with page_opener(browser, instance) as open_page:
        page = open_page("viewer", "#/archive")
        picker = page.locator("#archive-station")
        picker.wait_for(timeout=WAIT_MS)
        page.locator("#archive-runs").wait_for(timeout=WAIT_MS)
        ids = page.locator("#archive-runs tbody tr td:first-child").all_inner_texts()
        assert ids == [str(mine)]                                  # this station's run only
        assert picker.locator("option").all_inner_texts() == ["this station (bay-1)", "bay-2", "all stations"]
        picker.select_option("all")
        page.locator("#archive-runs th", has_text="station").wait_for(timeout=WAIT_MS)
        rows = [row.split("\t")[:3] for row in page.locator("#archive-runs tbody tr").all_inner_texts()]
        assert sorted(rows) == sorted([[str(mine), "bay-1", "pier at bay-1"], [str(other), "bay-2", "pier at bay-2"]])
        page.screenshot(path=str(tmp_path / "archive-stations.png"))
        picker.select_option("bay-2")
        expect(page.locator("#archive-runs th", has_text="station")).to_have_count(0, timeout=WAIT_MS)
        assert page.locator("#archive-runs tbody tr td:first-child").all_inner_texts() == [str(other)]
