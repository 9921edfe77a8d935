"""A backend restart explained on the page (a server of its own: it is restarted): the page
that was open reconnects and its banner says what restarted and what that changed
(pressure off, balance lost, the step counter, the open run closed as interrupted); the
run is reopened from it; it survives navigation, a page opened later shows it too until
dismissed; and the monitor's charts and min/max hold nothing of the old time base."""

from __future__ import annotations

import pytest
from box_motion import command, step_to, wait_status
from conftest import page_opener, served
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
LIVE_TIMEOUT_MS = 30_000
STEP_X_M = 0.004


@pytest.fixture(scope="module")
def instance():
    with served("lbcb-restart-banner-") as started:
        yield started


def _ready(client) -> None:
    assert client.post("/api/control/claim").status_code == 200
    command(client, "auto_balance")
    wait_status(client, lambda s: s["balanced"] and s["phase"] == "idle")
    command(client, "pressure", state="low")
    command(client, "pressure", state="high")


def _chart_times(page) -> tuple[float, float]:
    """The monitor's actuator chart: the oldest time it shows, and the worker's time now (s)."""
    return page.evaluate("""() => [Number(document.querySelector('#monitor-actuator-chart').dataset.first),
                                   window.__live.latest.time]""")


def test_a_restart_is_explained_and_the_interrupted_run_reopened(browser, instance):
    with page_opener(browser, instance) as open_page:
        page = open_page("operator", "#/monitor")
        page.evaluate("import('/js/core/live.js').then(({ live }) => { window.__live = live; })")
        expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
        expect(page.locator("#restart")).to_be_hidden()          # a first start is no restart
        with instance.client("operator") as operator:
            _ready(operator)
            run = operator.post("/api/runs", json={"specimen_name": "specimen A"}).json()
            step_to(operator, [STEP_X_M, 0, 0, 0, 0, 0])
            operator.post("/api/control/release")
        x_max = page.locator('[data-readout="measured_displacement.x.max"]')
        page.wait_for_function("el => Number(el.textContent) > 3.9", arg=x_max.element_handle(),
                               timeout=LIVE_TIMEOUT_MS)                 # mm: the step is in min/max
        page.wait_for_function("() => window.__live.latest.time > 8", timeout=LIVE_TIMEOUT_MS)
        page.select_option("#monitor-rate", "10")                # a new history, same time base:
        expect(page.locator(".stream-state")).to_have_text("live at 10 Hz")
        page.wait_for_timeout(500)
        assert float(x_max.text_content()) > 3.9                  # nothing forgotten

        instance.restart()
        banner = page.locator("#restart")
        expect(banner).to_be_visible(timeout=LIVE_TIMEOUT_MS)
        expect(banner.locator("#restart-title")).to_contain_text("The server and the control worker restarted at")
        for said in ("Pressure is now off.", "The step counter started again",
                     "Balance is lost: run the auto-balance",
                     f"Run {run['id']} (specimen A) was closed as interrupted"):
            expect(banner).to_contain_text(said)
        # the charts and the extremes start again with the new time base
        page.wait_for_function("() => window.__live.latest.time > 0.5 && "
                               "Number(document.querySelector('#monitor-actuator-chart').dataset.points) > 5",
                               timeout=LIVE_TIMEOUT_MS)
        first, now = _chart_times(page)
        assert 0 <= first <= now, (first, now)          # nothing older than the new worker's start
        assert abs(float(x_max.text_content())) < 0.1, x_max.text_content()

        page.goto(f"{instance.url}/#/settings")                  # a navigation keeps it
        expect(banner).to_be_visible()
        page.click("#sb-claim")
        expect(page.locator("#sb-control")).to_contain_text("you")
        page.click(f"#restart-reopen-{run['id']}")
        expect(banner).to_contain_text(f"Run {run['id']} is open again")
        with instance.client("operator") as operator:
            assert operator.get(f"/api/runs/{run['id']}").json()["stopped_at"] is None
        page.click("#sb-release")

        later = open_page("viewer", "#/archive")                  # opened after the restart
        expect(later.locator("#restart-title")).to_contain_text("restarted", timeout=LIVE_TIMEOUT_MS)
        later.click("#restart-dismiss")
        expect(later.locator("#restart")).to_be_hidden()
        later.reload()
        later.wait_for_selector("#sb-connection:text('live')", timeout=LIVE_TIMEOUT_MS)
        later.wait_for_timeout(1000)
        expect(later.locator("#restart")).to_be_hidden()          # dismissed in this browser
        expect(banner).to_be_visible()                            # not in the other one
