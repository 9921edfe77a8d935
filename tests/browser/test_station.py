"""A station of two boxes in Chromium (virtual clock, a server of its own): the Station page
shows both boxes; a station step sent from the page moves both (seen in each box's own
status through the API, not in the page's text); the shell's E-STOP and Hold stop every box; an
admin switches the hold-all policy from the page and a card's E-STOP then stops its box
alone; a refused station step is said and moves no box; the control and monitor pages get a
box selector and command or show box B."""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

import pytest
from playwright.sync_api import expect

from box_motion import wait_until
from conftest import Server, page_opener

pytestmark = pytest.mark.browser
STATION = {"name": "two piers", "boxes": [{"id": "A"}, {"id": "B", "placement": {"position_m": [1.5, 0, 0]}}]}
WAIT_MS = 20_000              # a poll (1 s) and an answer, on a loaded machine
STEP_WAIT_MS = 120_000        # a station step: both boxes ramp and hold
SETTLE_S = 90.0
POSE_TOLERANCE_M = 50e-6      # a converged ramp-hold step ends within the servo tolerance
SLOW = {"ramp_time_s": 600.0, "hold_time_s": 0.3}     # still ramping when the page holds


@contextlib.contextmanager
def station_served():
    """A started two-box :class:`Server`: the station document installed in its data folder first."""
    from backend.core.config import Settings
    from backend.runtime.station import install_station
    from control_worker.station.config import StationConfig

    tmp = Path(tempfile.mkdtemp(prefix="lbcb-station-"))
    instance = Server(data_dir=tmp / "data")
    try:
        install_station(Settings(data_dir=instance.data_dir), StationConfig.read(STATION))
        instance.start()
        instance.create_users()
        with instance.client("admin") as admin:
            def answering() -> bool:
                return all(b["connected"] and b["worker"] for b in admin.get("/api/station").json()["box_states"])

            wait_until(answering, SETTLE_S, "every box's worker to answer")
        yield instance
    finally:
        instance.stop()
        shutil.rmtree(tmp, ignore_errors=True)


@pytest.fixture(scope="module")
def instance():
    with station_served() as server:
        yield server


def box_command(client, box: str, method: str, **params):
    response = client.post(f"/api/boxes/{box}/commands/{method}", json=params)
    assert response.status_code == 200, f"box {box} {method}: {response.status_code} {response.text}"
    return response.json()["result"]


def box_status(client, box: str) -> dict:
    return box_command(client, box, "status")


def wait_box(client, box: str, predicate, message: str) -> dict:
    return wait_until(lambda: (lambda s: s if predicate(s) else None)(box_status(client, box)), SETTLE_S,
                      f"box {box}: {message}")


def at_rest(instance, client) -> None:
    """Every box idle and fault-free (the admin takes control to get there), then control
    held by ``client``'s user."""
    with instance.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        for box in ("A", "B"):
            if box_status(admin, box)["phase"] not in ("idle", "fault", "e-stop"):
                box_command(admin, box, "cancel")
        assert admin.post("/api/station/reset").status_code == 200
        for box in ("A", "B"):
            wait_box(admin, box, lambda s: s["phase"] == "idle", "idle")
        assert admin.post("/api/control/release").status_code == 200
    assert client.post("/api/control/claim").status_code == 200


def pressure_high(client) -> None:
    """Every box through the safe start to high pressure (auto-balance, low, high)."""
    for box in ("A", "B"):
        status = box_status(client, box)
        if status["pressure"] == "high":
            continue
        if status["pressure"] != "off":
            box_command(client, box, "pressure", state="off")
        box_command(client, box, "auto_balance")
        wait_box(client, box, lambda s: s["balanced"] and s["phase"] == "idle", "balanced")
        box_command(client, box, "pressure", state="low")
        box_command(client, box, "pressure", state="high")


def test_the_station_page_shows_both_boxes(browser, instance):
    with page_opener(browser, instance) as open_page:
        page = open_page("viewer", "#/station")
        expect(page.locator('nav a[data-route="station"]')).to_be_visible()
        expect(page.locator("#estop")).to_have_text("E-STOP ALL")
        expect(page.get_by_test_id("station-name")).to_have_text("two piers · 2 boxes", timeout=WAIT_MS)
        for box in ("A", "B"):
            card = page.get_by_test_id(f"station-box-{box}")
            expect(card.get_by_test_id(f"station-{box}-worker")).to_contain_text("connected", timeout=WAIT_MS)
            expect(card.get_by_test_id(f"station-{box}-phase")).not_to_have_text("–")
            expect(card.get_by_test_id(f"station-{box}-preset")).to_contain_text("fifth-scale")
        expect(page.get_by_test_id("station-B-placement")).to_contain_text("1500.000")
        expect(page.get_by_test_id("station-hold-all")).to_contain_text("hold all")
        expect(page.locator("#station-estop-B")).to_be_disabled()          # a viewer may not e-stop


def test_a_station_step_from_the_page_moves_both_boxes(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        pressure_high(api)
        before = {box: box_status(api, box)["measured_pose"] for box in ("A", "B")}
        page = open_page("operator", "#/station")
        expect(page.get_by_test_id("station-holder")).to_have_text("you (operator)", timeout=WAIT_MS)
        expect(page.get_by_test_id("station-step-A-x")).not_to_have_value("", timeout=WAIT_MS)
        # a millimetre along A's x and 0.8 mm back along B's y from where the boxes are (mm on the page)
        page.get_by_test_id("station-step-A-x").fill(f"{before['A'][0] * 1e3 + 1.0:.3f}")
        page.get_by_test_id("station-step-B-y").fill(f"{before['B'][1] * 1e3 - 0.8:.3f}")
        page.click(".station-step-send")
        dialog = page.locator("dialog.confirm")
        expect(dialog).to_contain_text("A: x +")
        expect(dialog).to_contain_text("B: y -")
        expect(dialog).to_contain_text("others stay")
        dialog.locator(".confirm-ok").click()
        expect(page.get_by_test_id("station-step-verdict")).to_contain_text("converged", timeout=STEP_WAIT_MS)
        expect(page.get_by_test_id("station-step-result-B")).to_be_visible()

        after = {box: box_status(api, box)["measured_pose"] for box in ("A", "B")}
        assert after["A"][0] == pytest.approx(before["A"][0] + 1.0e-3, abs=POSE_TOLERANCE_M)
        assert after["B"][1] == pytest.approx(before["B"][1] - 0.8e-3, abs=POSE_TOLERANCE_M)
        # the DOFs left untouched stayed where they were
        assert after["A"][1] == pytest.approx(before["A"][1], abs=POSE_TOLERANCE_M)
        assert after["B"][0] == pytest.approx(before["B"][0], abs=POSE_TOLERANCE_M)


def test_the_shells_estop_stops_every_box(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        page = open_page("operator", "#/monitor")
        expect(page.locator("#estop")).to_have_text("E-STOP ALL", timeout=WAIT_MS)
        page.click("#estop")
        for box in ("A", "B"):
            wait_box(api, box, lambda s: s["phase"] in ("e-stop", "fault") and s["pressure"] == "off",
                     "stopped, pressure off")
        # each box's own e-stop, not one box's hold: both latched by the station e-stop
        assert {box_status(api, box)["fault"] for box in ("A", "B")} == {"e-stop"}
        page.goto(f"{instance.url}/#/station")
        for box in ("A", "B"):
            expect(page.get_by_test_id(f"station-{box}-phase")).to_have_text("e-stop", timeout=WAIT_MS)
        # the status bar's Reset clears every box's e-stop, not box A's alone
        page.click("#sb-reset")
        for box in ("A", "B"):
            wait_box(api, box, lambda s: s["phase"] == "idle" and not s["fault"], "reset")


def test_the_shells_hold_stops_every_boxs_motion(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        pressure_high(api)
        page = open_page("operator", "#/monitor")
        expect(page.locator("#hold")).to_be_enabled(timeout=WAIT_MS)
        for box in ("A", "B"):                     # a ramp of ten minutes on each box
            box_command(api, box, "step", target=[2e-3, 0, 0, 0, 0, 0], settings=SLOW)
            wait_box(api, box, lambda s: s["phase"] == "ramp", "ramping")
        page.click("#hold")
        for box in ("A", "B"):
            held = wait_box(api, box, lambda s: s["phase"] == "idle", "holding")
            assert held["measured_pose"][0] < 1e-3, f"box {box} went on to its target"


def test_a_load_dof_is_said_held_at_its_load_and_the_station_frame_takes_no_loads(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        page = open_page("operator", "#/station")
        expect(page.get_by_test_id("station-step-B-z")).not_to_have_value("", timeout=WAIT_MS)
        page.get_by_test_id("station-step-A-x").fill(f"{box_status(api, 'A')['measured_pose'][0] * 1e3 + 0.5:.3f}")
        page.get_by_test_id("station-step-B-z-load").check()
        page.get_by_test_id("station-step-B-z").fill("1.5")
        page.click(".station-step-send")
        dialog = page.locator("dialog.confirm")
        expect(dialog).to_contain_text("A: x +")
        expect(dialog).to_contain_text("B: z held at 1.500 kN; others stay")
        dialog.locator(".confirm-cancel").click()
        expect(dialog).to_have_count(0)

        page.get_by_test_id("station-step-frame").select_option("station")
        # B's pose seen from the station: its placement 1.5 m along x (earlier tests moved it by a millimetre at most)
        wait_until(lambda: abs(float(page.get_by_test_id("station-step-B-x").input_value()) - 1500.0) < 2.0,
                   WAIT_MS / 1000, "box B's x in the station's frame")
        page.get_by_test_id("station-step-A-x").fill("0.5")
        page.click(".station-step-send")
        expect(page.locator(".station-step .ctl-error[role=alert]")).to_contain_text("each box's own frame")
        expect(page.locator("dialog.confirm")).to_have_count(0)               # refused before asking


def test_a_refused_station_step_is_shown_and_moves_no_box(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        pressure_high(api)
        before = {box: box_status(api, box)["steps"] for box in ("A", "B")}
        page = open_page("operator", "#/station")
        expect(page.get_by_test_id("station-step-B-x")).not_to_have_value("", timeout=WAIT_MS)
        page.get_by_test_id("station-step-A-x").fill("0.5")
        page.get_by_test_id("station-step-B-x").fill("500")             # far outside box B's band
        page.click(".station-step-send")
        page.locator("dialog.confirm .confirm-ok").click()
        expect(page.get_by_test_id("station-step-refused")).to_contain_text("box B", timeout=STEP_WAIT_MS)
        expect(page.get_by_test_id("station-step-refused")).to_contain_text("nothing moved")
        assert {box: box_status(api, box)["steps"] for box in ("A", "B")} == before


def test_with_hold_all_off_a_cards_estop_stops_its_box_alone(browser, instance):
    with instance.client("operator") as api, instance.client("admin") as admin, \
            page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        try:
            page = open_page("admin", "#/station")
            expect(page.get_by_test_id("station-hold-all")).to_contain_text("hold all", timeout=WAIT_MS)
            page.get_by_test_id("station-hold-all-switch").click()
            dialog = page.locator("dialog.confirm")
            expect(dialog).to_contain_text("stops that box alone")
            dialog.locator(".confirm-ok").click()
            expect(page.get_by_test_id("station-hold-all")).to_contain_text("each box alone", timeout=WAIT_MS)
            assert admin.get("/api/station").json()["hold_all"] is False

            operator = open_page("operator", "#/station")
            expect(operator.locator("#station-estop-B")).to_be_enabled(timeout=WAIT_MS)
            operator.click("#station-estop-B")
            wait_box(api, "B", lambda s: s["phase"] == "e-stop", "e-stopped")
            expect(operator.get_by_test_id("station-B-phase")).to_have_text("e-stop", timeout=WAIT_MS)
            expect(operator.get_by_test_id("station-B-fault")).to_contain_text("emergency stop")
            assert box_status(api, "A")["phase"] == "idle"
            expect(operator.get_by_test_id("station-A-phase")).to_have_text("idle")
        finally:
            assert admin.put("/api/station/hold-all", json={"hold_all": True}).status_code == 200


def test_with_hold_all_a_cards_estop_holds_the_other_box_and_its_card_says_why(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        page = open_page("operator", "#/station")
        expect(page.locator("#station-estop-A")).to_be_enabled(timeout=WAIT_MS)
        page.click("#station-estop-A")
        wait_box(api, "B", lambda s: s["phase"] == "fault", "held")
        expect(page.get_by_test_id("station-A-phase")).to_have_text("e-stop", timeout=WAIT_MS)
        expect(page.get_by_test_id("station-B-fault")).to_contain_text("box A", timeout=WAIT_MS)
        expect(page.get_by_test_id("station-A-fault")).to_contain_text("held every box")


def test_the_control_and_monitor_pages_command_and_show_box_b(browser, instance):
    with instance.client("operator") as api, page_opener(browser, instance) as open_page:
        at_rest(instance, api)
        page = open_page("operator", "#/control")
        selector = page.locator("#control-box")
        expect(selector).to_be_visible(timeout=WAIT_MS)
        selector.select_option("B")
        expect(page.locator('.ctl-grid[data-box="B"]')).to_be_visible()
        for box in ("A", "B"):                       # pressure off: neither box is balanced
            box_command(api, box, "pressure", state="off")
        # a command from box B's panels reaches box B's worker, not A's
        page.get_by_text("Auto-balance", exact=True).click()
        wait_box(api, "B", lambda s: s["balanced"] and s["phase"] == "idle", "balanced from the page")
        assert box_status(api, "A")["balanced"] is False

        page.goto(f"{instance.url}/#/monitor")
        expect(page.locator("#monitor-box")).to_have_value("B", timeout=WAIT_MS)    # the box chosen stays
        page.wait_for_function("Number(document.querySelector('.monitor-page')?.dataset.samples) > 5",
                               timeout=WAIT_MS)
