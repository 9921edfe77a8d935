"""The control page driven in Chromium against a served virtual box: the
safe start with its interlock, the initial stiffness measured and a mixed step
with z in load control inside a run with notes, a limit trip shown, reset and backed off, a function path beyond the
limits refused, a previewed playlist and a jog, and the calibration through to
its tables and an admin's accept.

Each test brings the worker to a known state through the API first (the session's
server is shared with the other pages' tests); what is checked afterwards is the
worker's own answer (status, journaled steps, the configuration in use), not only the page.
"""

from __future__ import annotations

import contextlib
import json

import pytest
from playwright.sync_api import expect

from box_motion import command, wait_status, wait_until

pytestmark = pytest.mark.browser

STEP_TIMEOUT_S = 90.0
UI_TIMEOUT_MS = 20_000


def _give_control(server, role: str) -> None:
    """Control to ``role`` (the admin takes it over from whoever holds it)."""
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        if role != "admin":
            assert admin.post("/api/control/release").status_code == 200
    if role != "admin":
        with server.client(role) as client:
            assert client.post("/api/control/claim").status_code == 200


def _idle_pressure_off(client) -> None:
    """Nothing moving, no fault or latched trip, pressure off (so not balanced)."""
    if command(client, "status")["phase"] not in ("idle", "fault", "e-stop", "stopped"):
        command(client, "cancel")
        wait_status(client, lambda s: s["phase"] in ("idle", "fault", "e-stop", "stopped"), 20)
    command(client, "pressure", state="off")
    command(client, "fault_reset")


def _ready(client) -> None:
    """The safe start through the API: balanced, pressure high, idle."""
    _idle_pressure_off(client)
    command(client, "auto_balance")
    wait_status(client, lambda s: s["balanced"] and s["phase"] == "idle")
    command(client, "pressure", state="low")
    command(client, "pressure", state="high")


def _last_step(client) -> dict | None:
    """The last journaled step of the newest run, or None."""
    runs = client.get("/api/runs", params={"limit": 1}).json()
    if not runs:
        return None
    page = client.get(f"/api/runs/{runs[0]['id']}/steps", params={"limit": 1}).json()
    total = page["total"]
    if not total:
        return None
    return client.get(f"/api/runs/{runs[0]['id']}/steps", params={"offset": total - 1, "limit": 1}).json()["items"][0]


def _confirm(page) -> None:
    """Accept the confirmation the button just clicked asks for."""
    page.locator("dialog.confirm .confirm-ok").click()


def _type_kept(page, testid: str, text: str) -> None:
    """Type ``text`` into a target field and see it kept for a moment: a field is refilled with
    the measured value when the box's end of motion reaches the page, which a loaded machine
    may deliver just after the typing (the edit is then stale by design); typed again then."""
    field = page.get_by_test_id(testid)
    for _ in range(5):
        field.fill(text)
        page.wait_for_timeout(500)
        if field.input_value() == text:
            return
    raise AssertionError(f"{testid} kept being refilled: {field.input_value()!r}")


def _panel(page, title: str):
    """The control page's panel headed ``title``."""
    return page.locator("section.ctl-panel", has=page.locator(f"h2:text-is('{title}')"))


def test_auto_balance_then_pressure_on_and_the_interlock_says_why(server, page_as):
    _give_control(server, "operator")
    with server.client("operator") as operator:
        _idle_pressure_off(operator)
        page = page_as("operator", "#/control")
        safe = _panel(page, "Safe start")
        safe.get_by_role("button", name="Pressure low").click()
        alert = safe.locator(".ctl-error")
        alert.wait_for(state="visible", timeout=UI_TIMEOUT_MS)
        assert "auto-balance" in alert.inner_text()
        assert command(operator, "status")["pressure"] == "off"               # refused: nothing changed

        safe.get_by_role("button", name="Auto-balance").click()
        page.get_by_test_id("ctl-balance-progress").filter(has_text="balanced").and_(
            page.get_by_test_id("ctl-balance-progress").filter(has_not_text="not")).wait_for(timeout=60_000)
        assert alert.is_hidden()
        assert command(operator, "status")["balanced"]

        safe.get_by_role("button", name="Pressure low").click()
        _confirm(page)
        page.get_by_test_id("ctl-pressure").filter(has_text="low").wait_for(timeout=UI_TIMEOUT_MS)
        safe.get_by_role("button", name="Pressure high").click()
        _confirm(page)
        page.get_by_test_id("ctl-pressure").filter(has_text="high").wait_for(timeout=UI_TIMEOUT_MS)
        assert command(operator, "status")["pressure"] == "high"


def test_a_cartesian_step_with_z_in_load_control_in_a_run_with_notes(server, page_as):
    _give_control(server, "operator")
    with server.client("operator") as operator:
        _ready(operator)
        operator.post("/api/runs/stop", json={"exit_status": "aborted"})     # one an earlier test left open
        page = page_as("operator", "#/control")
        run = _panel(page, "Run")
        page.get_by_test_id("ctl-run-name").fill("pier P1")
        page.get_by_test_id("ctl-run-notes").fill("axial 2 kN, browser test")
        run.get_by_role("button", name="Start run").click()
        page.get_by_test_id("ctl-run-current").filter(has_text="pier P1").wait_for(timeout=UI_TIMEOUT_MS)
        opened = operator.get("/api/runs", params={"limit": 1}).json()[0]
        assert opened["stopped_at"] is None and opened["specimen_notes"] == "axial 2 kN, browser test"
        # mixed mode's first K, measured on the pier from the page
        stiffness = _panel(page, "Initial stiffness")
        stiffness.get_by_role("button", name="Measure stiffness").click()
        _confirm(page)
        page.locator("[data-testid=ctl-stiffness-source][data-source=measured]").wait_for(
            timeout=STEP_TIMEOUT_S * 1000)
        assert stiffness.locator(".ctl-error").is_hidden() and page.get_by_test_id("ctl-stiffness-table").is_visible()
        assert "condition number" in page.get_by_test_id("ctl-stiffness-quality").inner_text()
        assert command(operator, "stiffness_status")["source"] == "measured"
        before = command(operator, "status")["steps"]
        move = _panel(page, "Cartesian move")
        page.get_by_test_id("ctl-target-x").wait_for()
        wait_until(lambda: page.get_by_test_id("ctl-measured-x").inner_text() != "–", 20, "live values")
        move.get_by_role("button", name="Reset to measured").click()
        page.get_by_test_id("ctl-mode-z").select_option("load")
        assert "kN" in move.locator("tr", has=page.get_by_test_id("ctl-mode-z")).inner_text()
        page.get_by_test_id("ctl-target-z").fill("2")              # kN, compression (+Fz)
        move.get_by_role("button", name="Send step").click()
        _confirm(page)
        wait_status(operator, lambda s: s["steps"] > before and s["phase"] == "idle", STEP_TIMEOUT_S)
        assert move.locator(".ctl-error").is_hidden()
        step = wait_until(lambda: (lambda s: s if s and s["kind"] == "mixed-step" else None)(_last_step(operator)),
                     20, "the mixed step in the run")
        assert step["converged"]
        assert abs(step["loads"][2] - 2000.0) <= 50.0              # the load tolerance, N
        measured_z = float(page.get_by_test_id("ctl-measured-z").inner_text())
        assert abs(measured_z - 2.0) < 0.2                          # the page shows Fz in kN

        page.get_by_test_id("ctl-run-reason").fill("done")
        run.get_by_role("button", name="Stop run").click()
        page.get_by_test_id("ctl-run-current").filter(has_text="No run open").wait_for(timeout=UI_TIMEOUT_MS)
        stopped = operator.get(f"/api/runs/{opened['id']}").json()
        assert stopped["exit_status"] == "success" and stopped["reason"] == "done"
        steps = operator.get(f"/api/runs/{opened['id']}/steps").json()["items"]
        assert [s["kind"] for s in steps] == ["stiffness-probe", "mixed-step"]     # both went into this run


def test_a_limit_trip_is_shown_reset_and_the_back_off_move_works(server, page_as):
    with server.client("admin") as admin:
        _give_control(server, "admin")
        _idle_pressure_off(admin)
        settings = admin.get("/api/settings").json()
        limits = admin.get("/api/settings/limits").json()
        tight = {**limits, "load": {**limits["load"], "upper": [1000.0, *limits["load"]["upper"][1:]]}}
        answer = admin.put("/api/settings", json={**settings, "limits": tight})
        assert answer.status_code == 200, answer.text
        try:
            _ready(admin)
            command(admin, "step", target=[0.0] * 6)                 # from the origin
            wait_status(admin, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)
            page = page_as("admin", "#/control")
            move = _panel(page, "Cartesian move")
            safe = _panel(page, "Safe start")
            page.get_by_test_id("ctl-target-x").wait_for()
            move.get_by_role("button", name="Reset to measured").click()
            page.get_by_test_id("ctl-target-x").fill("0.5")        # mm: Fx ≈ 3.7 kN on the pier, limit 1 kN
            move.get_by_role("button", name="Send step").click()
            _confirm(page)
            page.get_by_test_id("ctl-trips").filter(has_text="cartesian-load").wait_for(timeout=STEP_TIMEOUT_S * 1000)
            phase = command(admin, "status")["phase"]
            assert phase in ("idle", "stopped")                          # the trip held, the step ended
            # The page refills the fields once it sees the step end (phase, step counter: the
            # telemetry, which may come after the trips list): type only after that.
            expect(page.locator("#sb-phase")).to_have_text(phase, timeout=UI_TIMEOUT_MS)
            _type_kept(page, "ctl-target-x", "0.6")                      # further out: refused while latched
            move.get_by_role("button", name="Send step").click()
            _confirm(page)
            move.locator(".ctl-error").wait_for(state="visible", timeout=UI_TIMEOUT_MS)
            assert "reset" in move.locator(".ctl-error").inner_text()

            safe.get_by_role("button", name="Reset trips / fault").click()
            page.get_by_test_id("ctl-trips").filter(has_text="none").wait_for(timeout=UI_TIMEOUT_MS)
            steps = command(admin, "status")["steps"]
            expect(page.locator("#sb-phase")).to_have_text(command(admin, "status")["phase"], timeout=UI_TIMEOUT_MS)
            _type_kept(page, "ctl-target-x", "0")                  # back off, into the band
            move.get_by_role("button", name="Send step").click()
            _confirm(page)
            wait_status(admin, lambda s: s["steps"] > steps and s["phase"] == "idle", STEP_TIMEOUT_S)
            assert move.locator(".ctl-error").is_hidden()
            step = _last_step(admin)
            assert step["converged"] and abs(step["measured_cartesian"][0]) < 1e-4
            assert abs(step["loads"][0]) < 1000.0
            assert page.get_by_test_id("ctl-trips").inner_text() == "none"
        finally:
            _idle_pressure_off(admin)
            answer = admin.put("/api/settings", json=settings)
            assert answer.status_code == 200, answer.text


@contextlib.contextmanager
def _box_without_specimen(server):
    """The served box restarted with no specimen (a box is calibrated bare: the RC pier
    trips the actuator-force limit on the paths), and restarted as it was afterwards."""
    path = server.data_dir / "worker-config.json"
    original = path.read_text()
    document = json.loads(original)
    document["hardware"]["specimen"] = {"kind": "none"}
    path.write_text(json.dumps(document))
    server.restart()
    try:
        yield
    finally:
        path.write_text(original)
        server.restart()


def test_the_calibration_runs_to_its_tables_and_an_admin_accepts_it(server, page_as):
    with _box_without_specimen(server), server.client("admin") as admin:
        _give_control(server, "admin")
        _ready(admin)
        page = page_as("admin", "#/control")
        calibration = _panel(page, "Calibration")
        page.get_by_test_id("ctl-cal-path-0-0").wait_for()
        assert float(page.get_by_test_id("ctl-cal-path-0-0").input_value()) == pytest.approx(45.72)  # Table 4.1
        for testid, value in (("ctl-cal-scale", "0.4"), ("ctl-cal-samples", "20"), ("ctl-cal-iterations", "2"),
                              ("ctl-cal-ramp", "0.3"), ("ctl-cal-hold", "0.05")):
            page.get_by_test_id(testid).fill(value)
        calibration.get_by_role("button", name="Start calibration").click()
        _confirm(page)
        page.get_by_test_id("ctl-cal-lengths").wait_for(timeout=240_000)
        for table in ("ctl-cal-errors", "ctl-cal-increments", "ctl-cal-sensitivity-1",
                      "ctl-cal-sensitivity-4", "ctl-cal-crosstalk", "ctl-cal-accuracy"):
            assert page.get_by_test_id(table).is_visible(), table
        pending = admin.get("/api/calibration").json()
        assert pending["state"] == "pending"

        page.get_by_test_id("ctl-cal-config-name").fill("browser-calibrated")
        calibration.get_by_role("button", name="Accept calibration").click()
        page.get_by_test_id("ctl-cal-state").filter(has_text="no calibration pending").wait_for(timeout=UI_TIMEOUT_MS)
        assert all(not error.is_visible() for error in calibration.locator(".ctl-error").all())
        in_use = admin.get("/api/settings").json()
        assert in_use["calibration"]["initial_lengths_m"] == pending["initial_lengths_after_m"]
        versions = admin.get("/api/configurations/browser-calibrated/versions").json()
        assert any((v["document"].get("calibration") or {}).get("initial_lengths_m")
                   == pending["initial_lengths_after_m"] for v in versions)


def test_a_path_beyond_the_limits_is_refused_and_a_previewed_playlist_and_a_jog_run(server, page_as):
    _give_control(server, "operator")
    with server.client("operator") as operator:
        _ready(operator)
        command(operator, "step", target=[0.0] * 6, settings={"ramp_time_s": 0.5, "hold_time_s": 0.2})
        wait_status(operator, lambda s: s["phase"] == "idle", STEP_TIMEOUT_S)
        page = page_as("operator", "#/control")
        generator = _panel(page, "Function generator")
        page.get_by_test_id("ctl-fg-verdict").filter(has_text="Within the limits").wait_for(timeout=UI_TIMEOUT_MS)
        page.get_by_test_id("ctl-fg-amplitude-0").fill("30")        # mm: the band is ±25.4 mm
        page.get_by_test_id("ctl-fg-verdict").filter(has_text="Leaves the limits").wait_for(timeout=UI_TIMEOUT_MS)
        steps = command(operator, "status")["steps"]
        generator.get_by_role("button", name="Start function").click()
        generator.locator(".ctl-error").filter(has_text="not started").wait_for(timeout=UI_TIMEOUT_MS)
        status = command(operator, "status")
        assert status["phase"] == "idle" and status["steps"] == steps      # nothing was sent

        playlist = _panel(page, "Playlist")
        page.get_by_test_id("ctl-pl-text").fill("x,y,z,rx,ry,rz\n0.3,0,0,0,0,0\n0,0,0,0,0,0\n")
        playlist.get_by_role("button", name="Run playlist").click()      # not previewed yet: refused
        playlist.locator(".ctl-error").filter(has_text="preview").wait_for(timeout=UI_TIMEOUT_MS)
        playlist.get_by_role("button", name="Preview").click()
        assert page.get_by_test_id("ctl-pl-rows").locator("tbody tr").count() == 2
        page.get_by_test_id("ctl-pl-verdict").filter(has_text="2 steps within the limits").wait_for()
        playlist.get_by_role("button", name="Run playlist").click()
        _confirm(page)
        wait_status(operator, lambda s: s["steps"] >= steps + 2 and s["phase"] == "idle", STEP_TIMEOUT_S)
        assert all(not error.is_visible() for error in playlist.locator(".ctl-error").all())

        jog = _panel(page, "Actuator jog")
        page.get_by_test_id("ctl-jog-actuator").select_option("Y1")
        steps = command(operator, "status")["steps"]
        # the worker's step counter (a step's "step" is its number in the run)
        before = wait_until(lambda: (lambda s: s if s and s["worker_step"] == steps else None)(
            _last_step(operator)), 20, "the playlist's last step stored")
        jog.get_by_role("button", name="+ Jog").click()
        wait_status(operator, lambda s: s["steps"] > steps and s["phase"] == "idle", STEP_TIMEOUT_S)
        after = wait_until(lambda: (lambda s: s if s and s["worker_step"] > steps else None)(
            _last_step(operator)), 20, "the jog's step stored")
        assert after["strokes"][2] - before["strokes"][2] == pytest.approx(1e-4, abs=2e-5)   # 0.1 mm on Y1


def test_the_preview_draws_the_path_the_worker_will_run(server, page_as):
    """waveform.js against control_worker.control.function_generator: same w(t) for every
    shape, and the envelope the worker checks (centre ± |amplitude|)."""
    from control_worker.control.function_generator import FunctionGenerator, FunctionSettings, waveform

    page = page_as("viewer", "#/control")
    shapes = [{"shape": shape, "space": "cartesian", "amplitude": [2e-3, 0, -1e-3, 0, 0.01, 0],
               "frequency_hz": 0.7, "cycles": 2.5, "offset": [0.0] * 6,
               **({"end_frequency_hz": 2.0} if shape == "sweep" else {})}
              for shape in ("sine", "triangle", "square", "ramp", "sweep")]
    times = [k * 0.037 for k in range(100)]
    centre = [1e-3, 0, 0, 0, 0, 0]
    computed = page.evaluate("""async ([shapes, times, centre]) => {
        const w = await import("/js/control/waveform.js");
        return shapes.map((s) => ({ values: times.map((t) => w.waveform(s, t)), duration: w.durationS(s),
                                     extremes: w.envelopeExtremes(s, centre) }));
    }""", [shapes, times, centre])
    for params, js in zip(shapes, computed):
        settings = FunctionSettings.model_validate(params)
        assert js["values"] == pytest.approx([waveform(settings, t) for t in times], abs=1e-9), params["shape"]
        assert js["duration"] == pytest.approx(settings.duration_s)
        envelope = FunctionGenerator(settings, centre, 0.0).envelope()
        assert js["extremes"][0] == pytest.approx([min(p[j] for p in envelope) for j in range(6)])
        assert js["extremes"][1] == pytest.approx([max(p[j] for p in envelope) for j in range(6)])


def test_remote_control_is_switched_on_and_off_from_the_control_page(server, page_as):
    """Remote coordinators may step the box only while whoever holds control
    has enabled it; the panel shows the state the backend reports."""
    with server.client("viewer") as viewer:
        assert viewer.get("/api/gateway").json()["remote_control"] is False
        page = page_as("viewer", "#/control")
        remote = _panel(page, "Remote control")
        expect(remote.get_by_test_id("ctl-remote-state")).to_have_text("Disabled")
        expect(remote.get_by_role("button", name="Enable remote control")).to_be_disabled()
        _give_control(server, "operator")
        page = page_as("operator", "#/control")
        remote = _panel(page, "Remote control")
        remote.get_by_role("button", name="Enable remote control").click()
        _confirm(page)
        expect(remote.get_by_test_id("ctl-remote-state")).to_have_text("Enabled")
        assert viewer.get("/api/gateway").json()["remote_control"] is True
        remote.get_by_role("button", name="Disable remote control").click()
        expect(remote.get_by_test_id("ctl-remote-state")).to_have_text("Disabled")
        assert viewer.get("/api/gateway").json()["remote_control"] is False
