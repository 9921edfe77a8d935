"""The settings page in the header's units: lengths in mm with the SI value beside, the
box preset a choice of the four presets, and a configuration saved unchanged equal to
the settings it was shown from (no round trip through mm changes a bit), a typed value
saved as its SI value."""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from control_worker.geometry import PRESETS

pytestmark = pytest.mark.browser
TOLERANCE = '[data-path="ramp_hold.tolerance_m.0"]'
NOISE_RZ = '[data-path="mixed_mode.noise_floor.5"]'


def _saved(server, name: str) -> dict:
    with server.client("operator") as client:
        return client.get(f"/api/configurations/{name}").json()["document"]


def _settings(server) -> dict:
    with server.client("operator") as client:
        return client.get("/api/settings").json()


def test_settings_show_lab_units_with_si_beside_and_save_exactly(page_as, server):
    settings = _settings(server)
    page = page_as("operator", "#/settings")
    tolerance = settings["ramp_hold"]["tolerance_m"][0]
    expect(page.locator(TOLERANCE)).to_have_value(f"{tolerance * 1e3:g}")            # m → mm
    row = page.locator(".field", has=page.locator(TOLERANCE))
    expect(row.locator("label").first).to_have_text("tolerance (mm)")
    expect(row.locator(".si-note")).to_contain_text(f"{tolerance:.1e} m".replace("e-0", "e-"))     # as JS writes it
    # an angle in degrees, a load tolerance in kN and kN·m
    noise = page.locator(NOISE_RZ)
    assert float(noise.input_value()) == pytest.approx(settings["mixed_mode"]["noise_floor"][5] * 57.29578, rel=1e-5)
    expect(page.locator('label[for]', has_text="load tolerance (kN, kN·m)")).to_have_count(1)

    preset = page.locator('select[data-path="hardware.preset"]')
    assert preset.locator("option").all_inner_texts() == list(PRESETS)
    expect(preset).to_have_value(settings["hardware"]["preset"])

    # saved unchanged: the document is the one shown, to the bit
    page.fill("#config-name", "units round trip")
    page.click("#config-save")
    expect(page.locator('.config-item[data-name="units round trip"]')).to_contain_text("v1")
    assert _saved(server, "units round trip") == settings

    # a typed value is converted back to SI; nothing else moves
    page.fill(TOLERANCE, "0.05")
    expect(row.locator(".si-note")).to_contain_text("5.0e-5 m")
    page.click("#config-save")
    expect(page.locator('.config-item[data-name="units round trip"]')).to_contain_text("v2")
    changed = _saved(server, "units round trip")
    assert changed["ramp_hold"]["tolerance_m"][0] == 5e-5
    changed["ramp_hold"]["tolerance_m"][0] = tolerance
    assert changed == settings

    # SI in the header: the same values in m, no note beside
    page.select_option("#units", "si")
    expect(page.locator(TOLERANCE)).to_have_value("0.00005")
    expect(row.locator(".si-note")).to_have_text("")
    expect(page.locator(".field", has=page.locator(TOLERANCE)).locator("label").first).to_have_text("tolerance (m)")
    page.select_option("#units", "lab")
    expect(page.locator(TOLERANCE)).to_have_value("0.05")
