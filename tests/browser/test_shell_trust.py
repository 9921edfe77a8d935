"""The shell an operator can trust on the shared server: Hold beside E-STOP stops a motion
where the box is (at 1280×800 and 820×1180), tooltips said once, a
"Loading…" placeholder while a page loads, and a favicon that is there."""

from __future__ import annotations

import time

import pytest
from box_motion import command, wait_status
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
LIVE_TIMEOUT_MS = 20_000
SLOW = {"ramp_time_s": 20.0, "hold_time_s": 0.3}      # a step slow enough to catch mid-way (s)
TARGET_X_M = 0.004


def _ready(client) -> None:
    """The operator takes control and brings pressure high through the safe start."""
    assert client.post("/api/control/claim").status_code == 200
    if command(client, "status")["pressure"] != "high":
        command(client, "pressure", state="off")
        command(client, "auto_balance")
        wait_status(client, lambda s: s["balanced"] and s["phase"] == "idle")
        command(client, "pressure", state="low")
        command(client, "pressure", state="high")


def _measured_x(page) -> float:
    return page.evaluate("window.__live.latest.measured_displacement[0]")


def test_hold_beside_the_estop_stops_a_slow_step_where_the_box_is(page_as, server):
    page = page_as("operator", "#/settings")
    problems = []
    page.on("response", lambda r: r.status >= 400 and problems.append(f"{r.status} {r.url}"))
    expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
    hold, estop = page.locator("#hold"), page.locator("#estop")
    expect(hold).to_be_disabled()                        # the operator does not hold control yet
    with server.client("operator") as operator:
        try:
            _ready(operator)
            expect(hold).to_be_enabled(timeout=5_000)
            command(operator, "step", target=[TARGET_X_M, 0, 0, 0, 0, 0], load_axes=[], settings=SLOW)
            page.evaluate("import('/js/core/live.js').then(({ live }) => { window.__live = live; })")
            page.wait_for_function("() => window.__live.latest.measured_displacement[0] > 0.0005",
                                   timeout=LIVE_TIMEOUT_MS)
            hold.click()
            expect(page.locator(".toast", has_text="Holding: motion cancelled")).to_be_visible()
            wait_status(operator, lambda s: s["phase"] == "idle", timeout_s=5.0)
            time.sleep(0.5)                                     # the pistons settle (the clock runs fast)
            held = _measured_x(page)
            time.sleep(1.0)
            assert 0.0005 < held < TARGET_X_M - 0.001, held     # stopped mid-way, not at the target
            assert abs(_measured_x(page) - held) < 2e-5         # and it stays there (noise: µm)
            # Hold and E-STOP side by side in the header, on a laptop and on a tablet held upright
            for viewport in ({"width": 1280, "height": 800}, {"width": 820, "height": 1180}):
                page.set_viewport_size(viewport)
                expect(hold).to_be_visible()
                a, b = hold.bounding_box(), estop.bounding_box()
                header = page.locator("#header").bounding_box()
                assert abs(a["y"] - b["y"]) < 8 and 0 < b["x"] - (a["x"] + a["width"]) < 24, (viewport, a, b)
                assert b["y"] + b["height"] <= header["y"] + header["height"], viewport
        finally:
            command(operator, "cancel")
            wait_status(operator, lambda s: s["phase"] in ("idle", "fault", "e-stop"))
            command(operator, "step", target=[0, 0, 0, 0, 0, 0], load_axes=[],
                    settings={"ramp_time_s": 0.5, "hold_time_s": 0.2})
            wait_status(operator, lambda s: s["phase"] != "ramp" and s["phase"] != "hold")
            operator.post("/api/control/release")
    # the favicon is linked and served: nothing the page asked for was missing
    icon = page.evaluate("document.querySelector('link[rel=icon]').href")
    assert page.request.get(icon).status == 200 and icon.endswith("/favicon.svg")
    assert problems == [], problems


def test_a_disabled_controls_reason_is_said_once_however_often_the_session_changes(page_as):
    page = page_as("viewer", "#/control")
    page.wait_for_selector("#page-control [data-needs]")
    titles = page.evaluate("""async () => {
        const { session } = await import('/js/core/session.js');
        for (const holder of ['someone', null, 'someone', null]) session.setHolder(holder);
        return [...document.querySelectorAll('[data-needs]')].map((el) => el.title);
    }""")
    assert titles and all(t.count("(needs") == 1 for t in titles), [t for t in titles if t.count("(needs") != 1]


def test_a_page_shows_loading_until_its_module_has_mounted(page_as, server):
    page = page_as("operator", "#/settings")
    expect(page.locator("#page-settings")).to_be_visible()
    held = []                                         # the page module's request, answered later
    page.route("**/js/pages/archive.js", held.append)
    page.evaluate("location.hash = '#/archive'")
    expect(page.locator("#page-loading")).to_have_text("Loading the Archive page…")
    expect(page.locator("#main")).to_have_attribute("aria-busy", "true")
    assert page.locator("#page-archive > *").count() == 0
    held[0].continue_()
    expect(page.locator("#page-loading")).to_have_count(0, timeout=LIVE_TIMEOUT_MS)
    expect(page.locator("#main")).not_to_have_attribute("aria-busy", "true")
    assert page.locator("#page-archive > *").count() > 0
