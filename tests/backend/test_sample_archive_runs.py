"""The continuous archive at a run's edges (backend.runtime.archive): a run's start and stop
flush the archive first, so a run shorter than one archive pass (a second) keeps the samples
taken while it was open, and none of them go to the run that follows."""

from __future__ import annotations

import time

import pytest

from api_fixtures import running_app

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def api(tmp_path_factory):
    with running_app(tmp_path_factory.mktemp("archive-edges") / "data") as api:
        yield api


def _samples(api, run_id: int) -> dict:
    return api.get(f"/api/runs/{run_id}/samples", params={"max_points": 100_000}).json()


def test_a_run_shorter_than_an_archive_pass_keeps_its_samples(api):
    api.ready()
    time.sleep(1.2)                                      # the archive's pass has its read position
    started = api.post("/api/runs", json={"specimen_name": "short", "specimen_notes": ""})
    assert started.status_code == 201, started.text
    run_id = started.json()["id"]
    t_start = api.status()["time"]
    api.step([0.5e-3, 0, 0, 0, 0, 0])                    # on the virtual clock: well under a second
    t_end = api.status()["time"]
    stopped = api.post("/api/runs/stop", json={"exit_status": "success"})
    assert stopped.status_code == 200, stopped.text
    kept = _samples(api, run_id)
    times = [row[kept["columns"].index("time")] for row in kept["rows"]]
    assert times, "the run kept no continuous data"
    assert max(times) >= t_end - 0.1 and min(times) <= t_start + 0.5, (min(times), max(times), t_start, t_end)
    # the next run starts with what came after the stop, not the short run's tail
    after = api.post("/api/runs", json={"specimen_name": "after", "specimen_notes": ""})
    assert after.status_code == 201, after.text
    time.sleep(1.5)
    api.post("/api/runs/stop", json={"exit_status": "success"})
    later = _samples(api, after.json()["id"])
    later_times = [row[later["columns"].index("time")] for row in later["rows"]]
    assert later_times and min(later_times) > max(times)
