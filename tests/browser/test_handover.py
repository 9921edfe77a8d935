"""Control handed over through a whole session in Chromium, two operators' browsers on a
server of their own: A claims and steps, B asks, A's page shows the request and A
accepts; A claims back; A logs out in the middle of a motion and B's page says control
is free and the box holds; an admin takes over from B with a reason, and B's page says
why."""

from __future__ import annotations

import os

import pytest
from playwright.sync_api import expect

from box_motion import SHORT, command, wait_status
from conftest import page_opener, served

pytestmark = pytest.mark.browser
LIVE_TIMEOUT_MS = 20_000
WAIT_MS = 15_000          # a poll (1-2 s) and a request, on a loaded machine
OPERATOR_B = ("operator-b", "operator-b-pass-1234")
SCREENSHOTS = os.environ.get("LBCB_OM_HANDOVER_SHOTS")      # a folder: the test saves what it saw
SLOW = {"ramp_time_s": 600.0, "hold_time_s": 0.3}           # still ramping when A logs out


@pytest.fixture(scope="module")
def instance():
    with served("lbcb-h1-handover-") as server:
        with server.client("admin") as admin:           # the second operator, as an admin makes one
            response = admin.post("/api/users", json={"username": OPERATOR_B[0], "password": OPERATOR_B[1],
                                                      "role": "operator"})
            assert response.status_code == 201, response.text
        server.credentials["operator-b"] = OPERATOR_B
        yield server


def _shot(page, name: str) -> None:
    if SCREENSHOTS:
        page.screenshot(path=os.path.join(SCREENSHOTS, f"h1-{name}.png"))


def _live(page) -> None:
    expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)


def _send(page, method: str, params: dict) -> dict:
    """A worker command sent from the page, as its panels send them."""
    return page.evaluate("""async ([method, params]) => {
        const { sendCommand } = await import('/js/core/commands.js');
        return await sendCommand(method, params);
    }""", [method, params])


def test_request_accept_claim_back_logout_and_takeover(browser, instance):
    with instance.client("operator") as a_api, instance.client("admin") as admin_api, \
            page_opener(browser, instance) as open_page:
        a = open_page("operator", "#/settings")
        b = open_page("operator-b", "#/settings")
        for page in (a, b):
            _live(page)
            expect(page.locator("#sb-control")).to_have_text("nobody", timeout=WAIT_MS)

        # A claims, brings the box up and steps from the page
        a.click("#sb-claim")
        expect(a.locator("#sb-control")).to_have_text("you (operator)", timeout=WAIT_MS)
        expect(b.locator("#sb-control")).to_have_text("operator", timeout=WAIT_MS)
        expect(b.locator("#sb-claim")).to_be_hidden(timeout=WAIT_MS)
        command(a_api, "auto_balance")
        wait_status(a_api, lambda s: s["balanced"] and s["phase"] == "idle")
        command(a_api, "pressure", state="low")
        command(a_api, "pressure", state="high")
        assert _send(a, "step", {"target": [1e-3, 0, 0, 0, 0, 0], "settings": SHORT})["started"] == "step"
        wait_status(a_api, lambda s: s["phase"] == "idle" and s["steps"] >= 1)

        # B asks; A's page shows who asks and the time left; A accepts; B holds
        b.click("#sb-request")
        expect(b.locator("#sb-handover")).to_contain_text("waiting for operator to answer", timeout=WAIT_MS)
        expect(a.locator("#sb-handover")).to_contain_text("operator-b asks for control", timeout=WAIT_MS)
        expect(a.locator("#sb-handover")).to_contain_text("s left", timeout=WAIT_MS)
        _shot(a, "request-prompt")
        a.click("#sb-accept")
        expect(b.locator("#sb-control")).to_have_text("you (operator-b)", timeout=WAIT_MS)
        expect(a.locator("#sb-control")).to_have_text("operator-b", timeout=WAIT_MS)
        expect(b.locator("#sb-handover")).to_be_hidden(timeout=WAIT_MS)
        expect(b.locator(".toast", has_text="operator handed control to operator-b")).to_be_visible(timeout=WAIT_MS)

        # A claims back once B releases
        b.click("#sb-release")
        expect(a.locator("#sb-claim")).to_be_visible(timeout=WAIT_MS)
        a.click("#sb-claim")
        expect(a.locator("#sb-control")).to_have_text("you (operator)", timeout=WAIT_MS)

        # A logs out in the middle of a motion: B's page says control is free and the box holds
        assert _send(a, "step", {"target": [2e-3, 0, 0, 0, 0, 0], "settings": SLOW})["started"] == "step"
        wait_status(a_api, lambda s: s["phase"] in ("ramp", "converge"))
        expect(b.locator("#sb-control")).to_have_text("operator", timeout=WAIT_MS)
        a.click("#logout")
        expect(a.locator("#login-username")).to_be_visible(timeout=WAIT_MS)
        expect(b.locator("#sb-control")).to_have_text("nobody", timeout=WAIT_MS)
        expect(b.locator("#sb-handover")).to_contain_text("operator left (logged out): control is free",
                                                          timeout=WAIT_MS)
        expect(b.locator("#sb-handover")).to_contain_text("the box holds", timeout=WAIT_MS)
        expect(b.locator(".toast-error", has_text="operator left (logged out)")).to_be_visible(timeout=WAIT_MS)
        expect(b.locator("#sb-phase")).to_have_text("idle", timeout=WAIT_MS)
        expect(b.locator("#sb-pressure")).to_have_text("high")        # pressure as it was
        _shot(b, "holder-left")
        held = command(admin_api, "status")
        assert held["phase"] == "idle" and held["pressure"] == "high" and held["interruptions"] >= 1
        expect(b.locator("#sb-claim")).to_be_visible(timeout=WAIT_MS)

        # B claims; an admin takes over with a reason, asked in a dialog; B's page says why
        b.click("#sb-claim")
        expect(b.locator("#sb-control")).to_have_text("you (operator-b)", timeout=WAIT_MS)
        admin = open_page("admin", "#/settings")
        _live(admin)
        expect(admin.locator("#sb-takeover")).to_be_visible(timeout=WAIT_MS)
        admin.click("#sb-takeover")
        dialog = admin.locator("dialog.confirm")
        expect(dialog).to_contain_text("Take control over from operator-b?", timeout=WAIT_MS)
        expect(dialog.locator(".confirm-ok")).to_be_disabled()        # no reason, no takeover
        dialog.locator("#handover-reason").fill("the specimen shows a crack: inspection")
        _shot(admin, "takeover-reason")
        dialog.locator(".confirm-ok").click()
        expect(admin.locator("#sb-control")).to_have_text("you (admin)", timeout=WAIT_MS)
        expect(b.locator(".toast-error", has_text="admin admin took control from operator-b: "
                                                  "the specimen shows a crack")).to_be_visible(timeout=WAIT_MS)
        expect(b.locator("#sb-control")).to_have_text("admin", timeout=WAIT_MS)
        _shot(b, "taken-over")
        events = admin_api.get("/api/events", params={"limit": 50}).json()
        kinds = [e["kind"] for e in events if e["kind"].startswith("control-")]
        for kind in ("control-claim", "control-request", "control-handover", "control-release",
                     "control-session-ended", "control-takeover"):
            assert kind in kinds, (kind, kinds)
