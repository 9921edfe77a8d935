"""The Cartesian move form holds the box's measured pose: after a stiffness probe and
after an e-stop (the box sags with pressure off) then a fault reset and a new safe
start, *Send step* on a form nobody touched moves the box by less than the servo
tolerance (the configuration's ramp_hold.tolerance_m, per actuator). The strokes are
read from the worker's telemetry (a second's average) before and after.

A server of its own: the e-stop leaves the box where it sagged to.
"""

from __future__ import annotations

import time

import pytest

from box_motion import command, ready_to_move, wait_status, wait_until
from conftest import page_opener, served

pytestmark = pytest.mark.browser

UI_TIMEOUT_MS = 20_000
STEP_TIMEOUT_S = 90.0
PROBE_RAMP = {"ramp_time_s": 1.0, "hold_time_s": 0.5, "tolerance_m": [3e-6] * 6}    # slow enough to open the page in

# The strokes the page's telemetry received over ``ms`` milliseconds, averaged per actuator.
_AVERAGE_STROKES = """async (ms) => {
  const { live } = await import("/js/core/live.js");
  const rows = [];
  const off = live.subscribe((m) => { if (m.type === "sample") rows.push(m.values.stroke); });
  await new Promise((resolve) => setTimeout(resolve, ms));
  off();
  return rows[0].map((_, j) => rows.reduce((sum, row) => sum + row[j], 0) / rows.length);
}"""


@pytest.fixture(scope="module")
def instance():
    with served("lbcb-h2-targets-") as server:
        yield server


def _panel(page, title: str):
    return page.locator("section.ctl-panel", has=page.locator(f"h2:text-is('{title}')"))


def _send_untouched_step(page, admin) -> None:
    """Press *Send step* on the form as the page left it (confirming it, if the page asks);
    wait until the step ended, or the page said there is nothing to move."""
    time.sleep(2.5)                          # the page's status poll and telemetry caught up
    steps = command(admin, "status")["steps"]
    _panel(page, "Cartesian move").get_by_role("button", name="Send step").click()
    ok = page.locator("dialog.confirm .confirm-ok")
    nothing = page.get_by_test_id("ctl-increments").filter(has_text="nothing to move")
    wait_until(lambda: command(admin, "status")["steps"] > steps or nothing.count() or ok.is_visible(),
               STEP_TIMEOUT_S, "the step, a confirmation, or nothing to move")
    if ok.is_visible():
        ok.click()
        wait_until(lambda: command(admin, "status")["steps"] > steps, STEP_TIMEOUT_S, "the step to end")
    wait_status(admin, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)


def _moved_by(page, admin) -> list[float]:
    """|stroke change| per actuator (m) over an untouched *Send step*."""
    before = page.evaluate(_AVERAGE_STROKES, 1000)
    _send_untouched_step(page, admin)
    after = page.evaluate(_AVERAGE_STROKES, 1000)
    return [abs(a - b) for a, b in zip(after, before)]


def test_an_untouched_step_after_a_stiffness_probe_stays_where_the_box_is(instance, browser):
    with instance.client("admin") as admin, page_opener(browser, instance) as open_page:
        tolerance = admin.get("/api/settings").json()["ramp_hold"]["tolerance_m"]
        ready_to_move(admin)
        command(admin, "step", target=[1e-3, 0, 0, 0, 0, 2e-3], settings={"ramp_time_s": 0.5, "hold_time_s": 0.3})
        wait_status(admin, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)
        page = open_page("admin", "#/control")

        # The page opened while the probe is away from its start (it filled the form then),
        # the probe ended before the step.
        start = command(admin, "status")["target_pose"]
        command(admin, "measure_stiffness", ramp=PROBE_RAMP)
        wait_until(lambda: max(abs(a - b) for a, b in zip(command(admin, "status")["target_pose"], start)) > 1e-5,
                   STEP_TIMEOUT_S, "the probe away from its start")
        page.reload()
        page.get_by_test_id("ctl-target-x").wait_for()
        wait_status(admin, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)
        assert command(admin, "stiffness_status")["source"] == "measured"
        moved = _moved_by(page, admin)
        assert all(m <= t for m, t in zip(moved, tolerance)), f"after the probe: moved {moved} m"


def test_an_untouched_step_after_an_e_stop_and_a_new_safe_start_stays_where_the_box_is(instance, browser):
    with instance.client("admin") as admin, page_opener(browser, instance) as open_page:
        tolerance = admin.get("/api/settings").json()["ramp_hold"]["tolerance_m"]
        ready_to_move(admin)
        page = open_page("admin", "#/control")
        page.get_by_test_id("ctl-target-x").wait_for()
        command(admin, "estop")
        wait_status(admin, lambda s: s["phase"] == "e-stop")
        time.sleep(3)                          # pressure off: the box sags under the specimen
        command(admin, "fault_reset")
        ready_to_move(admin)
        moved = _moved_by(page, admin)
        assert all(m <= t for m, t in zip(moved, tolerance)), f"after the e-stop: moved {moved} m"
