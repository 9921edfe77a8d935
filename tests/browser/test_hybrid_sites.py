"""The hybrid page says where each substructure runs (the form, from the model chosen; the
run panel, from the run's saved model), and its run list keeps up with runs the page is
not following (it showed 12 of 3999 steps while the run was at 120)."""

from __future__ import annotations

import copy

import pytest
from playwright.sync_api import expect

pytestmark = pytest.mark.browser
TIMEOUT_MS = 20_000


def _examples(client) -> dict:
    return {e["name"]: e["model"] for e in client.get("/api/hybrid/examples").json()}


def _three_sites(example: dict) -> dict:
    """sdof-experimental's column on each kind of site (the run is created, never started:
    neither the station's box nor the remote site is asked anything)."""
    model = copy.deepcopy(example)
    column = model["substructures"][0]
    model["substructures"] = [
        column,
        {**copy.deepcopy(column), "name": "station", "site": {"kind": "local"}},
        {**copy.deepcopy(column), "name": "far", "site": {"kind": "text", "host": "lab2.example.org", "port": 4000}},
    ]
    model["integrator"] = {**model["integrator"], "steps": 30}
    return model


def test_the_sites_are_named_and_the_run_list_keeps_up(page_as, server):
    with server.client("operator") as operator:
        assert operator.post("/api/control/claim").status_code == 200
        try:
            examples = _examples(operator)
            held = operator.post("/api/hybrid/runs", json={"model": _three_sites(examples["sdof-experimental"])})
            assert held.status_code == 201, held.text
            page = page_as("viewer", "#/hybrid")
            # the newest run, not ended, is opened: its panel says where each part runs
            sites = page.locator("#hybrid-run-sites")
            expect(sites.locator('li[data-substructure="column"]')).to_have_text(
                "column: in-process simulated box (fifth-scale-left; the station's box stays idle)")
            expect(sites.locator('li[data-substructure="station"]')).to_have_text("station: this station's box")
            expect(sites.locator('li[data-substructure="far"]')).to_have_text(
                "far: remote site lab2.example.org:4000 (text protocol)")
            # the form, from the example chosen
            choice = page.locator("#hybrid-model-choice")
            index = next(i for i, name in enumerate(examples) if name == "sdof-elastic")
            choice.select_option(str(index))
            expect(page.locator("#hybrid-model-sites")).to_have_text("all numerical: no box moves")
            index = next(i for i, name in enumerate(examples) if name == "sdof-experimental")
            choice.select_option(str(index))
            expect(page.locator("#hybrid-model-sites")).to_contain_text("the station's box stays idle")

            # a run the page does not follow, created and run to its end elsewhere: its row keeps up
            numerical = examples["sdof-elastic"]
            other = operator.post("/api/hybrid/runs", json={"model": {
                **numerical, "integrator": {**numerical["integrator"], "steps": 30}}}).json()
            assert operator.post(f"/api/hybrid/runs/{other['id']}/start").status_code == 200
            row = page.locator(f'#hybrid-runs tr[data-run="{other["id"]}"]')
            expect(row.locator(".run-status")).to_have_text("done", timeout=TIMEOUT_MS)
            expect(row.locator(".run-steps")).to_have_text("30 / 30")
            expect(page.locator("#hybrid-run-title")).to_contain_text(f"Run {held.json()['id']}")    # still followed
        finally:
            for run in operator.get("/api/hybrid/runs", params={"limit": 5}).json():
                if run["status"] in ("created", "running", "paused", "interrupted"):
                    operator.post(f"/api/hybrid/runs/{run['id']}/abort")
            assert operator.post("/api/control/release").status_code == 200
