"""The hybrid page in Chromium against a served virtual box: a run created
from a model file (one DOF whose restoring force comes from the served box's RC pier, a
few steps of the El Centro record) is started, followed (progress and plots), paused,
resumed and finished; an invalid model file shows the server's reason and creates
nothing; a viewer sees a run but may not act on it.

What is checked afterwards is the server's own answer (the run's status and steps),
not only the page.
"""

from __future__ import annotations

import json
import time

import pytest

from box_motion import command, ready_to_move, release_the_box, wait_until
from conftest import served

pytestmark = pytest.mark.browser


@pytest.fixture(scope="module")
def server():
    """A server of this module's own: a hybrid run leaves the served pier where its last
    step left it (loaded, maybe yielded), which the other pages' tests, sharing the
    session's server, do not expect."""
    with served("lbcb-browser-hybrid-") as instance:
        yield instance

UI_TIMEOUT_MS = 20_000
RUN_TIMEOUT_MS = 180_000
STEPS = 24
PIER_STIFFNESS_N_PER_M = 7.52e6         # the RC pier's elastic x stiffness (make_specimen("rc-pier"))
PERIOD_S = 0.5
ACTIONS = ("start", "pause", "resume", "abort")
QUIET_MS = 1500         # a window in which a page polling at ~2 Hz asks at least twice
GRACE_MS = 700          # for a poll under way to end


def _record_file(server) -> str:
    """The El Centro record's path, as the shipped sdof-elastic example has it (absolute)."""
    with server.client("viewer") as viewer:
        examples = {e["name"]: e["model"] for e in viewer.get("/api/hybrid/examples").json()}
    return examples["sdof-elastic"]["ground_motion"]["components"][0]["file"]


def _served_box_model(server, steps: int = STEPS) -> dict:
    """One DOF (T = 0.5 s, 5 % damping) on the served box's RC pier at specimen scale: each
    step is a ramp-hold on the served box."""
    mass = PIER_STIFFNESS_N_PER_M * (PERIOD_S / (2 * 3.141592653589793)) ** 2
    return {
        "name": "browser sdof on the served pier",
        "description": "tests/browser/test_hybrid_page.py",
        "dofs": ["x"],
        "mass": [mass],
        "stiffness": [[0.0]],
        "damping": [[2 * 0.05 * (PIER_STIFFNESS_N_PER_M * mass) ** 0.5]],
        "integrator": {"dt_s": 0.01, "alpha": -0.1, "steps": steps},
        "ground_motion": {"components": [{"file": _record_file(server), "format": "at2", "scale": 2.0,
                                          "direction": [1.0]}]},
        "substructures": [{
            "name": "pier", "kind": "experimental", "dofs": ["x"],
            "mapping": {"transform": {"x": [1.0]}, "displacement_scale": 1.0, "force_scale": 1.0},
            "site": {"kind": "local"},
            # entered by the user (the served box has none measured in these tests)
            "initial_stiffness": [[PIER_STIFFNESS_N_PER_M if i == j == 0 else (1.0e6 if i == j else 0.0)
                                   for j in range(6)] for i in range(6)],
            # Long ramps: the served box runs on the virtual clock, flat out while it moves, and
            # with 0.3 s ramps the whole run took ~0.5 s of wall time, over before Pause was pressed.
            "ramp_hold": {"ramp_time_s": 3.0, "hold_time_s": 0.1},
        }],
    }


@pytest.fixture
def operator_in_control(server):
    """The box at high pressure, the operator holding control; the box released afterwards."""
    with server.client("admin") as admin:
        ready_to_move(admin)
        assert admin.post("/api/control/release").status_code == 200
    with server.client("operator") as operator:
        assert operator.post("/api/control/claim").status_code == 200
        yield operator
    with server.client("admin") as admin:
        for run in admin.get("/api/hybrid/runs", params={"limit": 5}).json():
            if run["status"] in ("created", "running", "paused", "interrupted", "halted"):
                admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"})
                admin.post(f"/api/hybrid/runs/{run['id']}/abort")
        release_the_box(admin)


def _poll_counter(page, run_id: int):
    """A function giving how many times the page has asked for run ``run_id`` since now."""
    seen = []
    path = f"/api/hybrid/runs/{run_id}"
    page.on("request", lambda request: request.url.endswith(path) and request.method == "GET" and seen.append(1))
    return lambda: len(seen)


def _wait_for_poll(page, polls) -> None:
    deadline = time.monotonic() + UI_TIMEOUT_MS / 1000
    while polls() == 0:
        assert time.monotonic() < deadline, "the page did not poll again once visible"
        page.wait_for_timeout(100)


def _set_hidden(page, hidden: bool) -> None:
    """As if the tab were hidden (or shown again): document.hidden and the visibilitychange event."""
    page.evaluate("""(hidden) => {
        if (hidden) Object.defineProperty(document, "hidden", { value: true, configurable: true });
        else delete document.hidden;
        document.dispatchEvent(new Event("visibilitychange"));
    }""", hidden)


def _create_from_file(page, path) -> None:
    page.locator("#hybrid-model-choice option[value='0']").wait_for(state="attached", timeout=UI_TIMEOUT_MS)
    page.set_input_files("#hybrid-model-file", str(path))
    page.wait_for_function("document.querySelector('#hybrid-model-choice').value === 'file'",
                           timeout=UI_TIMEOUT_MS)
    create = page.locator("#hybrid-new-run button.hybrid-create")
    page.wait_for_selector("#hybrid-new-run button.hybrid-create:not([disabled])", timeout=UI_TIMEOUT_MS)
    create.click()


def _confirm(page, says: str) -> None:
    """Start and Resume ask first, saying where the run's parts run: confirm."""
    dialog = page.locator("dialog.confirm")
    dialog.wait_for(timeout=UI_TIMEOUT_MS)
    assert says in dialog.inner_text()
    dialog.locator(".confirm-ok").click()


def _status(page, status: str, timeout_ms: int = UI_TIMEOUT_MS) -> None:
    page.wait_for_selector(f"#hybrid-status[data-status='{status}']", timeout=timeout_ms)


def _points(page, chart: str) -> int:
    return int(page.locator(f"#{chart}").get_attribute("data-points") or 0)


def test_a_run_from_a_model_file_is_followed_paused_resumed_and_finished(server, page_as, operator_in_control,
                                                                          tmp_path):
    operator = operator_in_control
    path = tmp_path / "model.json"
    path.write_text(json.dumps(_served_box_model(server)))
    page = page_as("operator", "#/hybrid")
    _create_from_file(page, path)
    _status(page, "created")
    run = operator.get("/api/hybrid/runs", params={"limit": 1}).json()[0]
    assert (run["status"], run["total_steps"], run["name"]) == ("created", STEPS, "browser sdof on the served pier")
    assert page.locator("#hybrid-step").inner_text() == f"0 of {STEPS}"

    page.wait_for_selector("button.hybrid-start:not([disabled])", timeout=UI_TIMEOUT_MS)
    assert page.locator("button.hybrid-resume").is_disabled()
    page.click("button.hybrid-start")
    _confirm(page, "pier: this station's box")
    _status(page, "running")
    page.wait_for_function("Number(document.querySelector('#hybrid-progress').dataset.step) >= 2",
                           timeout=RUN_TIMEOUT_MS)
    wait_until(lambda: _points(page, "hybrid-history") >= 2 and _points(page, "hybrid-hysteresis") >= 2
          and _points(page, "hybrid-trajectory") >= 2, 20, "the plots to get points while the run runs")

    page.click("button.hybrid-pause")
    _status(page, "paused", RUN_TIMEOUT_MS)
    paused = operator.get(f"/api/hybrid/runs/{run['id']}").json()
    assert paused["status"] == "paused" and 0 < paused["step"] < STEPS
    time.sleep(1.5)                                           # held: no step is committed while paused
    assert operator.get(f"/api/hybrid/runs/{run['id']}").json()["step"] == paused["step"]
    assert page.locator("#hybrid-step").inner_text() == f"{paused['step']} of {STEPS}"
    assert page.locator("button.hybrid-pause").is_disabled()
    polls = _poll_counter(page, run["id"])
    page.wait_for_timeout(QUIET_MS)
    assert polls() >= 1                                       # a paused run is still followed
    _set_hidden(page, True)
    page.wait_for_timeout(GRACE_MS)                           # a poll under way when hidden may end
    polls = _poll_counter(page, run["id"])
    page.wait_for_timeout(QUIET_MS)
    assert polls() == 0                                       # hidden: no polling
    _set_hidden(page, False)
    _wait_for_poll(page, polls)

    page.wait_for_selector("button.hybrid-resume:not([disabled])", timeout=UI_TIMEOUT_MS)
    page.click("button.hybrid-resume")
    _confirm(page, "Goes on with")
    _status(page, "done", RUN_TIMEOUT_MS)
    finished = operator.get(f"/api/hybrid/runs/{run['id']}").json()
    assert finished["status"] == "done" and finished["step"] == STEPS and finished["error"] is None
    steps = operator.get(f"/api/hybrid/runs/{run['id']}/steps", params={"limit": 1000}).json()["items"]
    assert [s["index"] for s in steps] == list(range(1, STEPS + 1))
    for chart in ("hybrid-history", "hybrid-hysteresis", "hybrid-trajectory"):
        wait_until(lambda chart=chart: _points(page, chart) == STEPS, 20, f"{chart} to show every step")
    # The hysteresis starts on the pier: its measured x (mm) and Fx (kN) of the last step.
    last = steps[-1]["substructures"]["pier"]
    shown = page.locator("#hybrid-hysteresis")
    assert float(shown.get_attribute("data-last-x")) == pytest.approx(last["measured"][0] * 1e3, rel=1e-6)
    assert float(shown.get_attribute("data-last-y")) == pytest.approx(last["loads"][0] * 1e-3, rel=1e-6)
    assert page.locator("#hybrid-step").inner_text() == f"{STEPS} of {STEPS}"
    row = page.locator("#hybrid-runs tr", has=page.locator(f"button.hybrid-open-run[data-run='{run['id']}']"))
    row.locator("td[data-status='done']").wait_for(timeout=UI_TIMEOUT_MS)
    assert all(page.locator(f"button.hybrid-{action}").is_disabled() for action in ACTIONS)
    page.wait_for_timeout(GRACE_MS)
    polls = _poll_counter(page, run["id"])
    page.wait_for_timeout(QUIET_MS)
    assert polls() == 0                                       # ended: no more polling


def test_an_invalid_model_file_shows_the_servers_reason_and_creates_nothing(server, page_as, operator_in_control,
                                                                             tmp_path):
    operator = operator_in_control
    before = operator.get("/api/hybrid/runs", params={"limit": 1}).json()
    model = _served_box_model(server)
    model["integrator"]["alpha"] = -0.5                     # outside [−1/3, 0]
    path = tmp_path / "bad-model.json"
    path.write_text(json.dumps(model))
    page = page_as("operator", "#/hybrid")
    _create_from_file(page, path)
    error = page.locator("#hybrid-form-error")
    error.wait_for(state="visible", timeout=UI_TIMEOUT_MS)
    assert "alpha" in error.inner_text()
    assert operator.get("/api/hybrid/runs", params={"limit": 1}).json() == before

    path.write_text("{not json")
    page.set_input_files("#hybrid-model-file", str(path))
    page.wait_for_function("document.querySelector('#hybrid-form-error').textContent.includes('not JSON')",
                           timeout=UI_TIMEOUT_MS)


def test_a_viewer_sees_a_run_with_the_controls_disabled(server, page_as):
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        example = {e["name"]: e["model"] for e in admin.get("/api/hybrid/examples").json()}["sdof-elastic"]
        created = admin.post("/api/hybrid/runs", json={"model": {**example, "integrator": {
            **example["integrator"], "steps": 30}}})
        assert created.status_code == 201, created.text
        run_id = created.json()["id"]
        try:
            assert admin.post(f"/api/hybrid/runs/{run_id}/start").status_code == 200
            wait_until(lambda: admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] == "done", 60,
                  "the numerical run to finish")
        finally:
            admin.post("/api/control/release")
    page = page_as("viewer", "#/hybrid")
    page.click(f"button.hybrid-open-run[data-run='{run_id}']")
    _status(page, "done")
    page.wait_for_selector("#hybrid-history[data-points='30']", timeout=UI_TIMEOUT_MS)
    page.wait_for_selector("#hybrid-hysteresis[data-points='30']", timeout=UI_TIMEOUT_MS)
    assert page.locator("#hybrid-new-run button.hybrid-create").is_disabled()
    assert all(page.locator(f"button.hybrid-{action}").is_disabled() for action in ACTIONS)
    assert "needs control" in page.locator("#hybrid-new-run button.hybrid-create").get_attribute("title")

    # No substructure: the hysteresis is the global restoring force against the displacement, in the
    # user's units (mm, kN), and in SI once chosen.
    with server.client("viewer") as viewer:
        last = viewer.get(f"/api/hybrid/runs/{run_id}/steps", params={"after": 29}).json()["items"][0]
    shown = page.locator("#hybrid-hysteresis")
    assert float(shown.get_attribute("data-last-x")) == pytest.approx(last["displacement"][0] * 1e3, rel=1e-6)
    assert float(shown.get_attribute("data-last-y")) == pytest.approx(last["restoring_force"][0] * 1e-3, rel=1e-6)
    page.select_option("#units", "si")
    page.wait_for_selector("#hybrid-hysteresis-x option:has-text('(m)')", state="attached", timeout=UI_TIMEOUT_MS)
    shown = page.locator("#hybrid-hysteresis")
    wait_until(lambda: shown.get_attribute("data-last-x") and float(shown.get_attribute("data-last-x"))
          == pytest.approx(last["displacement"][0], rel=1e-6), 20, "the hysteresis in m")
    assert float(shown.get_attribute("data-last-y")) == pytest.approx(last["restoring_force"][0], rel=1e-6)
    assert page.locator("#hybrid-trajectory").count() == 0                      # no substructure, no trajectory


def test_a_halted_run_says_why_and_offers_resume_and_abort(server, page_as):
    """The box at pressure off refuses the first step: the run halts, the page says why and
    offers Resume (asking first; the box still off, it halts again) and Abort."""
    with server.client("admin") as admin:
        try:
            assert admin.post("/api/control/claim",
                              params={"force": "true", "reason": "test set-up"}).status_code == 200
            command(admin, "pressure", state="off")
            created = admin.post("/api/hybrid/runs", json={"model": _served_box_model(server)})
            assert created.status_code == 201, created.text
            page = page_as("admin", "#/hybrid")
            _status(page, "created")                     # the newest run, not ended: shown at once
            page.wait_for_selector("button.hybrid-start:not([disabled])", timeout=UI_TIMEOUT_MS)
            page.click("button.hybrid-start")
            _confirm(page, "This station's box moves")
            _status(page, "halted", RUN_TIMEOUT_MS)
            run_id = created.json()["id"]
            run = admin.get(f"/api/hybrid/runs/{run_id}").json()
            assert run["status"] == "halted" and run["error"].startswith("step 1: pier: ") and run["step"] == 0
            error = page.locator("#hybrid-run-error")
            assert error.is_visible() and run["error"] in error.inner_text()
            assert "Fix the cause, then Resume" in error.inner_text()
            page.wait_for_selector("button.hybrid-resume:not([disabled])", timeout=UI_TIMEOUT_MS)
            assert page.locator("button.hybrid-abort").is_enabled()
            assert page.locator("button.hybrid-start").is_disabled() and page.locator("button.hybrid-pause").is_disabled()
            page.click("button.hybrid-resume")
            _confirm(page, "Each box first goes back to where step 0 left it")
            wait_until(lambda: len(admin.get("/api/events", params={"kind": "hybrid-halted"}).json()) >= 2
                       and admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] == "halted", 60,
                       "the run to halt again (the box still at pressure off)")
            page.click("button.hybrid-abort")
            _status(page, "aborted")
            assert admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] == "aborted"
            assert all(page.locator(f"button.hybrid-{action}").is_disabled() for action in ACTIONS)
        finally:
            release_the_box(admin)
