"""The dashboard's shell in Chromium: login, the e-stop (one toast a press), a viewer's disabled controls
and refused commands, a limit trip reset and backed off from the status bar, and the
reconnect after the backend restarts (no page reload)."""

from __future__ import annotations

import time

import pytest
from playwright.sync_api import expect

from box_motion import ready_to_move, step_to

pytestmark = pytest.mark.browser
ROUTES = ("monitor", "control", "hybrid", "settings", "archive", "view3d")
LIVE_TIMEOUT_MS = 20_000


def _open_login(browser, server):
    context = browser.new_context(viewport={"width": 1280, "height": 800})
    page = context.new_page()
    page.goto(f"{server.url}/")
    expect(page.locator("#login-username")).to_be_visible()
    return context, page


def _log_in(page, username: str, password: str) -> None:
    page.fill("#login-username", username)
    page.fill("#login-password", password)
    page.click("#login-submit")


def test_a_wrong_password_is_refused_and_the_right_one_opens_the_dashboard(browser, server):
    context, page = _open_login(browser, server)
    try:
        username, password = server.credentials["operator"]
        _log_in(page, username, "not-the-password")
        expect(page.locator("#login-error")).to_contain_text("wrong username or password")
        expect(page.locator("#shell")).to_be_hidden()
        _log_in(page, username, password)
        expect(page.locator(f'body[data-user="{username}"]')).to_have_count(1)
        expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
        expect(page.locator("#sb-phase")).to_have_text("idle")
        expect(page.locator("#sb-box")).to_contain_text("fifth-scale")
        page.click("#logout")
        expect(page.locator("#login-username")).to_be_visible()
        assert page.evaluate("fetch('/api/auth/me').then(r => r.status)") == 401
    finally:
        context.close()


def test_repeated_failures_are_throttled_and_the_page_says_so(browser, server):
    context, page = _open_login(browser, server)
    try:
        for _ in range(6):                  # the username's allowance is 5 failures (core/login_throttle.py)
            _log_in(page, "nobody-at-all", "wrong-password-1")
            expect(page.locator("#login-submit")).to_be_enabled()
        expect(page.locator("#login-error")).to_contain_text("Too many failed logins")
    finally:
        context.close()


def test_the_estop_is_on_every_page_and_stops_the_box_at_once(page_as, server):
    page = page_as("operator")
    for route in ROUTES:
        page.goto(f"{server.url}/#/{route}")
        expect(page.locator("#estop")).to_be_visible()
        expect(page.locator("#estop")).to_be_enabled()
        assert page.locator("#estop").bounding_box()["y"] < 80            # in the header, never scrolled away
    page.goto(f"{server.url}/#/settings")       # a light page: the 3D view's software WebGL is slow here
    expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
    page.click("#estop")
    expect(page.locator("#sb-phase")).to_have_text("e-stop", timeout=5_000)
    # one press, one toast: the shell's and the status bar's (of the phase) are one event
    expect(page.locator(".toast-error")).to_have_count(1)
    page.wait_for_timeout(1500)          # the status bar's toast of the phase (after a status read) has come
    expect(page.locator(".toast")).to_have_count(1)
    page.evaluate("""import('/js/core/toasts.js').then(({ toast }) => {
        toast('Run 7 started', 'info'); toast('Run 7 started', 'info');
    })""")
    repeated = page.locator(".toast", has_text="Run 7 started")     # a repeat is counted, not stacked
    expect(repeated).to_have_count(1)
    expect(repeated.locator(".toast-count")).to_have_text("×2")
    # the latched e-stop is cleared from the status bar by whoever claims control
    page.click("#sb-claim")
    expect(page.locator("#sb-control")).to_contain_text("you")
    try:
        page.click("#sb-reset")
        expect(page.locator("#sb-phase")).to_have_text("idle", timeout=10_000)
    finally:
        page.click("#sb-release")
        expect(page.locator("#sb-control")).to_have_text("nobody")


def test_a_viewer_sees_the_controls_disabled_and_the_server_refuses_its_commands(page_as, server):
    page = page_as("viewer", "#/settings")
    expect(page.locator("#estop")).to_be_disabled()
    expect(page.locator("#sb-claim")).to_be_hidden()
    expect(page.locator("#settings-apply")).to_be_disabled()
    expect(page.locator("#config-save")).to_be_disabled()
    expect(page.locator("#attach-specimen")).to_be_disabled()
    statuses = page.evaluate("""async () => {
        const { sendCommand } = await import('/js/core/commands.js');
        const refused = (promise) => promise.then(() => 'accepted', (error) => error.status);
        return {
            rest: await fetch('/api/commands/estop', {method: 'POST'}).then((r) => r.status),
            socket: await refused(sendCommand('estop')),
            pressure: await refused(sendCommand('pressure', {state: 'low'})),
        };
    }""")
    assert statuses == {"rest": 403, "socket": 403, "pressure": 403}, statuses
    expect(page.locator("#sb-phase")).to_have_text("idle", timeout=LIVE_TIMEOUT_MS)


def _expose_live(page) -> None:
    """``window.__live``: the page's telemetry module (the same instance the shell uses)."""
    page.evaluate("import('/js/core/live.js').then(({ live }) => { window.__live = live; })")


def _until(predicate, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        assert time.monotonic() < deadline, "the box did not get there"
        time.sleep(0.2)
    return value


def test_a_limit_trip_is_shown_reset_and_backed_off_from_the_status_bar(page_as, server):
    page = page_as("admin")
    expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
    with server.client("admin") as admin:
        command = lambda method, **params: admin.post(f"/api/commands/{method}", json=params)   # noqa: E731
        settings = admin.get("/api/settings").json()
        # Back at the origin, where the pier is unloaded: a test before may have left the box
        # displaced and loaded past the band set below, which the settings would then refuse.
        ready_to_move(admin)
        step_to(admin, [0.0] * 6)
        try:
            limits = admin.get("/api/settings/limits").json()
            limits["load"]["lower"][0], limits["load"]["upper"][0] = -150.0, 150.0   # Fx: the pier trips it
            # A configuration change waits until the box is idle: whatever the test before left winding down.
            _until(lambda: command("status").json()["result"]["phase"] == "idle")
            changed = admin.put("/api/settings", json={**settings, "limits": limits})
            assert changed.status_code == 200, changed.text
            command("auto_balance")
            _until(lambda: command("status").json()["result"]["balanced"])
            command("pressure", state="low")
            command("pressure", state="high")
            assert command("move", pose=[0.003, 0, 0, 0, 0, 0]).status_code == 200
            expect(page.locator("#sb-limits")).to_contain_text("cartesian-load", timeout=LIVE_TIMEOUT_MS)
            expect(page.locator(".toast-error", has_text="Limit tripped").first).to_be_visible()
            page.click("#sb-reset")
            expect(page.locator("#sb-limits")).to_have_text("ok")
            page.click("#sb-backoff")
            expect(page.locator("#sb-backoff")).to_be_hidden()
            _expose_live(page)                                   # back where the pier is unloaded
            page.wait_for_function("() => Math.abs(window.__live.latest.measured_load[0]) < 100",
                                   timeout=LIVE_TIMEOUT_MS)
            expect(page.locator("#sb-phase")).to_have_text("idle", timeout=LIVE_TIMEOUT_MS)
            expect(page.locator("#sb-limits")).to_have_text("ok")
        finally:
            command("cancel")
            command("pressure", state="off")
            admin.put("/api/settings", json=settings)
            admin.post("/api/control/release")


def test_the_page_reconnects_after_the_backend_restarts_without_a_reload(page_as, server):
    page = page_as("viewer")
    expect(page.locator("#sb-connection")).to_have_text("live", timeout=LIVE_TIMEOUT_MS)
    page.evaluate("window.__notReloaded = true")
    server.stop()
    expect(page.locator("#banner")).to_be_visible(timeout=10_000)
    expect(page.locator("body.stale")).to_have_count(1)              # the values are greyed
    server.start()
    expect(page.locator("#banner")).to_be_hidden(timeout=LIVE_TIMEOUT_MS)
    expect(page.locator("#sb-connection")).to_have_text("live")
    expect(page.locator("body.stale")).to_have_count(0, timeout=5_000)
    assert page.evaluate("window.__notReloaded") is True
    assert page.locator('body[data-user="viewer"]').count() == 1          # still logged in
    # live again: the worker's time in the samples moves on
    _expose_live(page)
    before = page.evaluate("window.__live.latest.time")
    page.wait_for_function("before => window.__live.latest.time > before", arg=before, timeout=10_000)
