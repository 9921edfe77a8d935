"""The monitoring page: waveforms and the X–Y plot follow a step the worker runs, and the
charts are seeded from the server's history when the page (re)loads."""

from __future__ import annotations

import pytest

from box_motion import ready_to_move, step_to

pytestmark = pytest.mark.browser
WAIT_MS = 20_000
SEEDED_DRAW_MS = 8_000


def _number(page, selector: str, attribute: str) -> float:
    value = page.get_attribute(selector, attribute)
    return float(value) if value else float("nan")


def test_waveforms_and_xy_plot_follow_a_step(server, page_as):
    page = page_as("viewer", "#/monitor")
    page.wait_for_selector("#monitor-xy-chart[data-points]:not([data-points='0'])", timeout=WAIT_MS)
    draws_before = _number(page, "#monitor-actuator-chart", "data-draws")
    waveform_points = _number(page, "#monitor-actuator-chart", "data-points")
    xy_points = _number(page, "#monitor-xy-chart", "data-points")
    page.click("#monitor-xy-clear")                    # the X–Y trace starts afresh, the waveforms keep theirs
    page.wait_for_function("(before) => Number(document.querySelector('#monitor-xy-chart').dataset.points)"
                           " < Math.min(50, before / 2)", arg=xy_points, timeout=WAIT_MS)
    assert _number(page, "#monitor-actuator-chart", "data-points") >= waveform_points
    with server.client("admin") as admin:
        ready_to_move(admin)
        try:
            step_to(admin, [1.0e-3, 0, 0, 0, 0, 0])
            # x in mm (the default units): the X–Y plot's newest point and the Cartesian
            # waveform's x trace reach the step's 1 mm.
            page.wait_for_function(
                "() => Number(document.querySelector('#monitor-xy-chart').dataset.lastX) > 0.9"
                " && Number(document.querySelector('#monitor-cartesian-chart').dataset.last) > 0.9",
                timeout=WAIT_MS)
            assert _number(page, "#monitor-actuator-chart", "data-draws") > draws_before
            # the X–Y trace grows sample by sample (20 Hz); on a loaded machine the step can
            # finish before many have arrived, so wait for them rather than count at once
            page.wait_for_function(
                "() => Number(document.querySelector('#monitor-xy-chart').dataset.points) > 10",
                timeout=WAIT_MS)
            # the max readout saw the step (mm); readouts are redrawn at their own pace
            page.wait_for_function(
                "() => Number(document.querySelector(\"[data-readout='measured_displacement.x.max']\")"
                ".textContent) > 0.9", timeout=WAIT_MS)
        finally:
            step_to(admin, [0, 0, 0, 0, 0, 0])
            admin.post("/api/control/release")


def test_charts_are_seeded_from_history_on_reload(page_as):
    page = page_as("viewer", "#/monitor")
    page.wait_for_selector(".monitor-page[data-seeded]", timeout=WAIT_MS)
    page.reload()
    page.wait_for_selector(".monitor-page[data-seeded]", timeout=WAIT_MS)
    seeded = int(page.get_attribute(".monitor-page", "data-seeded"))
    assert seeded >= 100                 # seconds of the sample ring, not only what came since the load
    # Drawn from the seed at once; live samples alone would take 20 s at 20 Hz to fill it.
    page.wait_for_function(
        f"() => Number(document.querySelector('#monitor-actuator-chart').dataset.points) >= {min(seeded, 400)}",
        timeout=SEEDED_DRAW_MS)


def test_charts_pause_while_the_page_is_hidden(page_as):
    page = page_as("viewer", "#/monitor")
    page.wait_for_selector(".monitor-page[data-samples]", timeout=WAIT_MS)
    hide = ("(hidden) => { Object.defineProperty(document, 'hidden', {configurable: true, get: () => hidden});"
            " document.dispatchEvent(new Event('visibilitychange')); }")
    page.evaluate(hide, True)
    page.wait_for_timeout(200)                         # a frame already asked for may still draw
    draws = _number(page, "#monitor-actuator-chart", "data-draws")
    samples = _number(page, ".monitor-page", "data-samples")
    page.wait_for_function(f"() => Number(document.querySelector('.monitor-page').dataset.samples) >= {samples + 10}",
                           timeout=WAIT_MS)
    assert _number(page, "#monitor-actuator-chart", "data-draws") == draws     # samples came, nothing drawn
    page.evaluate(hide, False)
    page.wait_for_function(f"() => Number(document.querySelector('#monitor-actuator-chart').dataset.draws) > {draws}",
                           timeout=WAIT_MS)


def test_the_monitoring_rate_is_the_subscription_rate(page_as):
    page = page_as("viewer", "#/monitor")
    page.wait_for_selector(".monitor-page[data-samples]", timeout=WAIT_MS)
    page.select_option("#monitor-rate", "2")
    page.wait_for_selector(".stream-state:text('live at 2 Hz')", timeout=WAIT_MS)
    page.wait_for_timeout(500)          # 20 Hz samples still in flight on a loaded machine arrive first
    first = _number(page, ".monitor-page", "data-samples")
    page.wait_for_timeout(3000)
    received = _number(page, ".monitor-page", "data-samples") - first
    assert 1 <= received <= 12          # about 6 at 2 Hz (60 at the default 20 Hz)


def _telemetry_frames(page, seconds: float) -> tuple[int, int]:
    """(samples received over every /ws/telemetry socket of ``page`` in ``seconds``, sockets open)."""
    frames, sockets = [], []

    def watch(ws):
        if "/ws/telemetry" in ws.url:
            sockets.append(ws)
            ws.on("framereceived", lambda payload: frames.append(payload))

    page.on("websocket", watch)
    page.reload()
    page.wait_for_selector(".monitor-page[data-seeded]", timeout=WAIT_MS)
    for _ in range(int(WAIT_MS / 250)):         # the page's stream takes the shell's signals over
        if sum(1 for ws in sockets if not ws.is_closed()) == 1:         # once it delivers a sample
            break
        page.wait_for_timeout(250)
    start = len(frames)
    page.wait_for_timeout(seconds * 1000)
    samples = sum(1 for payload in frames[start:] if '"type": "sample"' in str(payload)
                  or '"type":"sample"' in str(payload))
    return samples, sum(1 for ws in sockets if not ws.is_closed())


def test_the_monitor_page_gets_telemetry_at_the_rate_set_not_twice_it(page_as):
    """At the default 20 Hz the page gets one stream of 20 samples a second (the shell's own
    socket closes while the Monitor's stream carries its signals), and the status bar stays live."""
    page = page_as("viewer", "#/monitor")
    samples, open_sockets = _telemetry_frames(page, 4.0)
    assert open_sockets == 1
    assert samples / 4.0 < 26, f"{samples / 4.0:.1f} samples/s at 20 Hz"
    assert page.text_content("#sb-connection") == "live"
    assert page.text_content("#sb-phase") not in ("", "–")
    # a slower monitoring rate gives the shell its own 20 Hz socket back
    page.select_option("#monitor-rate", "1")
    page.wait_for_function("() => !document.body.classList.contains('stale')", timeout=WAIT_MS)
    page.wait_for_timeout(2000)
    assert not page.evaluate("document.body.classList.contains('stale')")
    page.goto(page.url.replace("#/monitor", "#/archive"))            # leaving gives it back too
    page.wait_for_timeout(2000)
    assert not page.evaluate("document.body.classList.contains('stale')")


def test_moving_between_the_monitor_and_other_pages_under_motion_is_no_restart(server, page_as):
    """The Monitor's stream takes the shell's signals over and gives them back at every visit;
    their samples crossing for a moment must not read as the worker's clock going back."""
    from box_motion import command, wait_status

    page = page_as("viewer", "#/monitor")
    page.wait_for_timeout(2000)                 # a real restart shortly before (another test's) is said:
    if page.is_visible("#restart"):            # dismissed, it stays so for that restart
        page.click("#restart button:has-text('Dismiss')")
    with server.client("admin") as admin:
        ready_to_move(admin)
        command(admin, "function", shape="sine", space="cartesian", amplitude=[0.5e-3, 0, 0, 0, 0, 0],
                frequency_hz=0.5, cycles=100)
        try:
            for route in ("#/control", "#/monitor", "#/archive", "#/monitor", "#/settings", "#/monitor") * 2:
                page.goto(page.url.split("#")[0] + route)
                page.wait_for_timeout(700)
                assert page.is_hidden("#restart"), f"a restart banner after {route}: {page.text_content('#restart')}"
        finally:
            command(admin, "cancel")
            wait_status(admin, lambda s: s["phase"] == "idle")
            admin.post("/api/control/release")
