"""The settings page in Chromium: the form from the schema, the server's validation
errors beside it, admin-only limits, and a configuration saved, changed, diffed,
loaded back into the worker, exported and imported."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
RAMP = '[data-path="ramp_hold.ramp_time_s"]'
HOLD = '[data-path="ramp_hold.hold_time_s"]'


@contextlib.contextmanager
def _in_control(page):
    page.click("#sb-claim")
    expect(page.locator("#sb-control")).to_contain_text("you")
    try:
        yield
    finally:
        page.click("#sb-release")
        expect(page.locator("#sb-control")).to_have_text("nobody")


@pytest.fixture(autouse=True)
def _pressure_off(server):
    """Each test starts with the hydraulics off, whatever the test before left: with pressure on,
    applying settings or loading a configuration asks first (tested on its own below)."""
    from box_motion import command

    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        command(admin, "pressure", state="off")
        admin.post("/api/control/release")


def _settings(server) -> dict:
    with server.client("viewer") as client:
        return client.get("/api/settings").json()


def test_a_configuration_is_saved_changed_diffed_and_loaded_back(page_as, server):
    page = page_as("operator", "#/settings")
    original = _settings(server)["ramp_hold"]
    expect(page.locator(RAMP)).to_have_value(str(original["ramp_time_s"]).removesuffix(".0"))
    with _in_control(page):
        page.fill("#config-name", "browser round trip")
        page.click("#config-save")
        item = page.locator('.config-item[data-name="browser round trip"]')
        expect(item).to_contain_text("v1")

        page.fill(RAMP, "2.5")
        page.fill(HOLD, "1.25")
        page.click("#settings-apply")
        expect(page.locator(".toast").last).to_contain_text("loaded into the worker")
        assert _settings(server)["ramp_hold"]["ramp_time_s"] == 2.5
        # The row's version list is held back, so the diff is asked for before it arrives
        # (a slow link): the row must already know which two versions to compare.
        held = []
        page.route("**/api/configurations/*/versions", held.append)
        page.click("#config-save")                        # version 2: the changed values
        expect(item).to_contain_text("v2")

        item.locator(".config-diff-button").click()
        diff = page.locator("#config-diff")
        expect(diff).to_contain_text("version 1 → 2")
        expect(diff).to_contain_text("ramp_hold.ramp_time_s")
        expect(diff).to_contain_text("ramp_hold.hold_time_s")
        assert held, "the version list was not requested"
        for route in held:
            route.continue_()
        page.unroute("**/api/configurations/*/versions")

        item.locator("select").first.select_option("1")
        item.locator(".config-load").click()
        expect(page.locator(RAMP)).to_have_value(str(original["ramp_time_s"]).removesuffix(".0"))
        assert _settings(server)["ramp_hold"] == original

        with page.expect_download() as download:          # export version 1, import it: version 3
            item.locator(".config-export").click()
        exported = json.loads(Path(download.value.path()).read_text())
        assert exported["name"] == "browser round trip" and exported["version"] == 1
        page.set_input_files("#config-import", download.value.path())
        expect(item).to_contain_text("v3")
        with server.client("viewer") as client:
            imported = client.get("/api/configurations/browser round trip").json()
        assert imported["version"] == 3 and imported["document"] == exported["document"]


def test_the_servers_validation_errors_are_shown_beside_the_form_and_nothing_changes(page_as, server):
    page = page_as("operator", "#/settings")
    before = _settings(server)
    with _in_control(page):
        page.fill(RAMP, "-1")
        page.click("#settings-apply")
        errors = page.locator("#settings-errors")
        expect(errors).to_be_visible()
        expect(errors).to_contain_text("ramp_hold.ramp_time_s")
        expect(page.locator(f"{RAMP}.invalid")).to_have_count(1)
    assert _settings(server) == before


def test_limits_are_for_admins_only(page_as, server):
    switch = '[data-path="limits"] input[type="checkbox"]'
    operator = page_as("operator", "#/settings")
    expect(operator.locator(switch)).to_be_disabled()                # inside the disabled fieldset
    expect(operator.locator('[data-path="heartbeat_timeout_s"]')).to_be_disabled()
    expect(operator.locator(RAMP)).to_be_enabled()
    admin = page_as("admin", "#/settings")
    expect(admin.locator(switch)).to_be_enabled()
    admin.check(switch)
    with server.client("viewer") as client:
        in_force = client.get("/api/settings/limits").json()
    # switched on, the section starts from the limits in force (the preset's defaults), in mm
    expect(admin.locator('[data-path="limits.stroke.upper.0"]')).to_have_value(f'{in_force["stroke"]["upper"][0] * 1e3:.6g}')


def test_applying_settings_or_loading_a_configuration_under_pressure_asks_first(page_as, server):
    from box_motion import ready_to_move

    page = page_as("admin", "#/settings")
    original = _settings(server)["ramp_hold"]
    with server.client("admin") as admin:
        ready_to_move(admin)                            # pressure high, the admin in control
        expect(page.locator("#sb-control")).to_contain_text("you")
        expect(page.locator("#sb-pressure")).to_have_text("high")
        page.fill(RAMP, "2.75")
        page.click("#settings-apply")
        dialog = page.locator("dialog.confirm")
        expect(dialog).to_contain_text("Pressure is high")
        expect(dialog).to_contain_text("Changed: ramp_hold")
        dialog.locator(".confirm-cancel").click()       # Cancel: nothing reaches the worker
        expect(dialog).to_have_count(0)
        assert _settings(server)["ramp_hold"] == original
        page.click("#settings-apply")
        dialog.locator(".confirm-ok").click()
        expect(page.locator(".toast").last).to_contain_text("loaded into the worker")
        assert _settings(server)["ramp_hold"]["ramp_time_s"] == 2.75
        admin.put("/api/settings", json={**_settings(server), "ramp_hold": original}).raise_for_status()
