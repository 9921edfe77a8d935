"""A continuous hybrid run on the hybrid page: its error indicators plotted step by step with
the bounds it stops at, and a run whose bound is passed halts saying which indicator.

The run's steps are read back from the server and compared with what the page draws."""

from __future__ import annotations

import pytest

from box_motion import wait_until
from conftest import served

pytestmark = pytest.mark.browser

UI_TIMEOUT_MS = 20_000
STEPS = 300


@pytest.fixture(scope="module")
def server():
    with served("lbcb-browser-continuous-") as instance:
        yield instance


def _continuous_run(admin, bounds: dict | None = None) -> int:
    """A run of the damped sdof example (its simulated box), continuous at real time; started."""
    example = {e["name"]: e["model"] for e in admin.get("/api/hybrid/examples").json()}["sdof-damper-experimental"]
    example["integrator"]["steps"] = STEPS
    if bounds is not None:
        example["continuous"]["bounds"] = bounds
    created = admin.post("/api/hybrid/runs", json={"model": example})
    assert created.status_code == 201, created.text
    run_id = created.json()["id"]
    assert admin.post(f"/api/hybrid/runs/{run_id}/start").status_code == 200
    return run_id


def _ended(admin, run_id: int) -> dict:
    wait_until(lambda: admin.get(f"/api/hybrid/runs/{run_id}").json()["status"] not in ("created", "running"),
               120, "the continuous run to end")
    return admin.get(f"/api/hybrid/runs/{run_id}").json()


def test_the_indicators_are_plotted_with_their_bounds(server, page_as):
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        try:
            run_id = _continuous_run(admin, {"tracking_error_m": 0.01, "energy_error_ratio": 0.5})
            assert _ended(admin, run_id)["status"] == "done"
            last = admin.get(f"/api/hybrid/runs/{run_id}/steps", params={"after": STEPS - 1}).json()["items"][0]
        finally:
            admin.post("/api/control/release")
    indicators = last["indicators"]
    assert indicators["tracking_error_m"] > 0 and 0 <= indicators["energy_error_ratio"] < 0.5
    page = page_as("viewer", "#/hybrid")
    page.click(f"button.hybrid-open-run[data-run='{run_id}']")
    page.wait_for_selector(f"#hybrid-indicators[data-points='{STEPS}']", timeout=UI_TIMEOUT_MS)
    bounds = page.locator("#hybrid-indicator-bounds").inner_text()
    assert "tracking 10.000 mm" in bounds and "held load none" in bounds and "energy 50.00 %" in bounds
    # the first trace's last point is the last step's tracking error, in mm
    chart = page.locator("#hybrid-indicators")
    assert float(chart.get_attribute("data-last")) == pytest.approx(indicators["tracking_error_m"] * 1e3, rel=1e-6)


def test_a_bound_passed_halts_the_run_naming_the_indicator(server, page_as):
    with server.client("admin") as admin:
        assert admin.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
        try:
            run_id = _continuous_run(admin, {"tracking_error_m": 2e-5})
            run = _ended(admin, run_id)
        finally:
            admin.post("/api/control/release")
    # an in-process simulated box ends with its run's simulation: a failed run, not a halted one
    assert run["status"] == "failed" and "tracking error" in run["error"] and run["step"] < STEPS
    page = page_as("viewer", "#/hybrid")
    page.click(f"button.hybrid-open-run[data-run='{run_id}']")
    error = page.locator("#hybrid-run-error")
    error.wait_for(timeout=UI_TIMEOUT_MS)
    assert "passed its bound" in error.inner_text()
