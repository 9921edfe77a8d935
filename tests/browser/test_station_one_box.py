"""A station of one box (the shared server) keeps today's pages: no Station link, no box
selector on the control and monitor pages, the shell's E-STOP is the box's; the Station page,
opened by its address, shows the one box."""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
WAIT_MS = 20_000


def test_one_box_has_no_station_link_no_selector_and_its_own_estop(page_as):
    page = page_as("operator", "#/control")
    expect(page.locator(".ctl-grid")).to_be_visible(timeout=WAIT_MS)
    expect(page.locator('nav a[data-route="station"]')).to_be_hidden()
    expect(page.locator("#estop")).to_have_text("E-STOP")
    expect(page.locator("#control-box")).to_have_count(0)
    expect(page.locator("#control-station-step")).to_have_count(0)
    page.goto(page.url.split("#")[0] + "#/monitor")
    page.wait_for_function("Number(document.querySelector('.monitor-page')?.dataset.samples) > 0", timeout=WAIT_MS)
    expect(page.locator("#monitor-box")).to_have_count(0)


def test_the_station_page_of_one_box_shows_it(page_as):
    page = page_as("viewer", "#/station")
    expect(page.get_by_test_id("station-A-worker")).to_contain_text("connected", timeout=WAIT_MS)
    expect(page.get_by_test_id("station-box-B")).to_have_count(0)
    expect(page.get_by_test_id("station-name")).to_contain_text("1 box")
    expect(page.get_by_test_id("station-hold-all-switch")).to_be_hidden()     # nothing to hold but itself
