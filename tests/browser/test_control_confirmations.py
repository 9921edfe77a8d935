"""The control page asks before it acts, says how far it is, and keeps no stale message:

- raising pressure is confirmed, and from off *Pressure high* goes through low (the
  worker itself refuses off → high); *Send step* says what moves ("x moves +0.500 mm;
  pressure stays high"); Cancel changes nothing;
- a playlist shows "row k of N" with that row highlighted and the status bar's step
  counter advancing; a function "cycle k of N" and the seconds left;
- a refusal beside one panel's button is cleared by the next accepted motion from
  another, and "… reset the fault first" once the fault is reset;
- the initial stiffness shows its state at once ("loading…", then the worker's answer),
  whatever the box's phase (it waited for an idle box before).

On the shared server: each test leaves the box idle, fault-free and released.
"""

from __future__ import annotations

import time

import pytest

from box_motion import command, wait_status, wait_until

pytestmark = pytest.mark.browser

UI_TIMEOUT_MS = 20_000
STEP_TIMEOUT_S = 90.0


def _panel(page, title: str):
    return page.locator("section.ctl-panel", has=page.locator(f"h2:text-is('{title}')"))


def _dialog(page):
    dialog = page.locator("dialog.confirm")
    dialog.wait_for(state="visible", timeout=UI_TIMEOUT_MS)
    return dialog


def _control_to_operator(server):
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        assert admin.post("/api/control/release").status_code == 200
    with server.client("operator") as operator:
        assert operator.post("/api/control/claim").status_code == 200


def _balanced_pressure_off(client) -> None:
    command(client, "pressure", state="off")
    command(client, "fault_reset")
    command(client, "auto_balance")
    wait_status(client, lambda s: s["balanced"] and s["phase"] == "idle")


def test_pressure_and_a_step_are_confirmed_cancel_changes_nothing_and_stale_messages_go(server, page_as):
    _control_to_operator(server)
    with server.client("operator") as operator:
        _balanced_pressure_off(operator)
        page = page_as("operator", "#/control")
        safe, move = _panel(page, "Safe start"), _panel(page, "Cartesian move")
        page.get_by_test_id("ctl-pressure").filter(has_text="off").wait_for(timeout=UI_TIMEOUT_MS)

        safe.get_by_role("button", name="Pressure high").click()
        dialog = _dialog(page)
        assert "Raise pressure to high?" in dialog.inner_text() and "through low" in dialog.inner_text()
        dialog.locator(".confirm-cancel").click()
        time.sleep(0.5)
        assert command(operator, "status")["pressure"] == "off"                # cancelled: nothing changed
        safe.get_by_role("button", name="Pressure high").click()
        _dialog(page).locator(".confirm-ok").click()
        page.get_by_test_id("ctl-pressure").filter(has_text="high").wait_for(timeout=UI_TIMEOUT_MS)
        assert command(operator, "status")["pressure"] == "high"               # off → low → high
        assert safe.locator(".ctl-error").is_hidden()

        # An untouched form: nothing to move. x edited: marked, and the increment said.
        increments = page.get_by_test_id("ctl-increments")
        increments.filter(has_text="nothing to move").wait_for(timeout=UI_TIMEOUT_MS)
        x = float(page.get_by_test_id("ctl-target-x").input_value())
        page.get_by_test_id("ctl-target-x").fill(f"{x + 0.5:.3f}")
        assert page.get_by_test_id("ctl-edited-x").is_visible() and page.get_by_test_id("ctl-edited-y").is_hidden()
        said = increments.inner_text()                                          # "x moves +0.499 mm; others stay"
        assert said.startswith("x moves +") and said.endswith("mm; others stay"), said
        assert float(said.split("+")[1].split(" ")[0]) == pytest.approx(0.5, abs=0.005)
        steps = command(operator, "status")["steps"]
        move.get_by_role("button", name="Send step").click()
        dialog = _dialog(page)
        assert "x moves +" in dialog.inner_text() and "pressure stays high" in dialog.inner_text()
        dialog.locator(".confirm-cancel").click()
        time.sleep(0.5)
        status = command(operator, "status")
        assert status["steps"] == steps and status["phase"] == "idle"           # cancelled: nothing sent
        move.get_by_role("button", name="Reset to measured").click()
        assert page.get_by_test_id("ctl-edited-x").is_hidden()
        increments.filter(has_text="nothing to move").wait_for(timeout=UI_TIMEOUT_MS)

        # A refusal beside the function generator's button, cleared by a step from the Cartesian panel.
        generator = _panel(page, "Function generator")
        page.get_by_test_id("ctl-fg-amplitude-0").fill("30")                   # mm: beyond the ±25.4 mm band
        generator.get_by_role("button", name="Start function").click()
        refusal = generator.locator(".ctl-error")
        refusal.filter(has_text="not started").wait_for(timeout=UI_TIMEOUT_MS)
        page.get_by_test_id("ctl-fg-amplitude-0").fill("0")
        page.get_by_test_id("ctl-target-x").fill(f"{x + 0.2:.3f}")
        move.get_by_role("button", name="Send step").click()
        _dialog(page).locator(".confirm-ok").click()
        wait_status(operator, lambda s: s["steps"] > steps and s["phase"] == "idle", STEP_TIMEOUT_S)
        assert refusal.is_hidden()

        # "… reset the fault first" while e-stopped, gone once the fault is reset.
        command(operator, "estop")
        page.get_by_test_id("ctl-phase").filter(has_text="e-stop").wait_for(timeout=UI_TIMEOUT_MS)
        page.get_by_test_id("ctl-target-x").fill(f"{x + 2:.3f}")          # well clear of the box sagging
        move.get_by_role("button", name="Send step").click()
        _dialog(page).locator(".confirm-ok").click()
        fault = move.locator(".ctl-error")
        fault.filter(has_text="reset the fault first").wait_for(timeout=UI_TIMEOUT_MS)
        command(operator, "fault_reset")
        fault.wait_for(state="hidden", timeout=UI_TIMEOUT_MS)


def test_a_playlist_shows_its_row_and_the_step_counter_moves_and_a_function_its_cycle(server, page_as):
    _control_to_operator(server)
    with server.client("operator") as operator:
        _balanced_pressure_off(operator)
        command(operator, "pressure", state="low")
        command(operator, "pressure", state="high")
        page = page_as("operator", "#/control")
        playlist = _panel(page, "Playlist")
        page.get_by_test_id("ctl-pl-text").fill("x,y,z,rx,ry,rz\n" + "".join(
            f"{0.1 * k:.1f},0,0,0,0,0\n" for k in (1, 2, 3, 4, 5, 0)))
        playlist.get_by_role("button", name="Preview").click()
        playlist.get_by_role("button", name="Run playlist").click()
        _dialog(page).locator(".confirm-ok").click()
        seen = set()
        counters = set()

        def running_row():
            shown = page.evaluate("""() => ({
              text: document.querySelector('[data-testid=ctl-pl-progress]').hidden ? ''
                : document.querySelector('[data-testid=ctl-pl-progress]').textContent,
              rows: [...document.querySelectorAll('[data-testid=ctl-pl-rows] tbody tr')]
                .map((tr) => tr.classList.contains('ctl-running')),
              step: document.getElementById('sb-step').textContent })""")
            counters.add(shown["step"].split("·")[0].strip())
            if shown["text"]:
                k = int(shown["text"].split("row ")[1].split(" of ")[0])
                assert shown["text"].endswith("of 6") and shown["rows"].index(True) == k - 1, shown
                seen.add(k)
            return len(seen) >= 2 and command(operator, "status")["phase"] == "idle"

        wait_until(running_row, STEP_TIMEOUT_S, "two rows of the playlist shown running")
        page.get_by_test_id("ctl-pl-progress").wait_for(state="hidden", timeout=UI_TIMEOUT_MS)
        assert len(counters) >= 3, counters                       # the status bar's step counter moved on

        generator = _panel(page, "Function generator")
        page.get_by_test_id("ctl-fg-amplitude-0").fill("0.5")
        page.get_by_test_id("ctl-fg-frequency").fill("0.5")
        page.get_by_test_id("ctl-fg-cycles").fill("3")
        generator.get_by_role("button", name="Start function").click()
        dialog = _dialog(page)
        assert "3.0 cycles at 0.50 Hz: 6.0 s" in dialog.inner_text()
        dialog.locator(".confirm-ok").click()
        progress = page.get_by_test_id("ctl-fg-progress")
        progress.filter(has_text="of 3").filter(has_text="s left").wait_for(timeout=UI_TIMEOUT_MS)
        wait_status(operator, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)
        progress.wait_for(state="hidden", timeout=UI_TIMEOUT_MS)


def test_the_initial_stiffness_shows_its_state_at_once_even_while_the_box_is_e_stopped(server, page_as):
    _control_to_operator(server)
    with server.client("operator") as operator:
        command(operator, "estop")                  # not idle: the panel waited for idle before
        try:
            page = page_as("viewer", "#/control")
            source = page.get_by_test_id("ctl-stiffness-source")
            assert source.inner_text() in ("Initial stiffness: loading…",) or source.get_attribute("data-source")
            page.locator("[data-testid=ctl-stiffness-source][data-source]").wait_for(timeout=UI_TIMEOUT_MS)
            assert source.inner_text().startswith("Initial stiffness: ")
        finally:
            command(operator, "fault_reset")
            assert operator.post("/api/control/release").status_code == 200
