"""A hybrid run on the backend's own box halts when its site fails, and resumes.

The backend runs in-process with a real control worker (its own process, the
simulated box with the aluminium column, the virtual clock). The SDOF of
``test_hybrid_resume.py`` (twice the ground motion) runs once from start to end (the reference), then again
with a failure at some step k:

- the worker killed with SIGKILL: the supervisor starts a new one, which holds
  (a fault, pressure low); the run is halted at step k, the box holding. After the
  safe start again (fault reset, auto-balance, pressure low then high) the run
  resumes: the box goes back to where step k − 1 left it, then step k onwards;
- a displacement limit that refuses step k's target: the run is halted at step k,
  nothing sent; an admin widens the limit and the run resumes.

Both end within the control error of the reference.
"""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from api_fixtures import running_app, wait_until
from control_worker.control.ramp_hold import DEFAULT_TOLERANCE_M
from control_worker.worker.config import WorkerConfig
from test_hybrid_resume import COLUMN, COLUMN_K, DISPLACEMENT_SCALE, STEPS
from test_hybrid_resume import _model as _resume_model

#: The control error at prototype scale: each step converges within the box's x tolerance.
CONTROL_ERROR_M = DEFAULT_TOLERANCE_M[0] / DISPLACEMENT_SCALE


def _model() -> dict:
    """``test_hybrid_resume``'s SDOF with El Centro ×10: 7.3 mm, 1.5 mm at the box (the column
    elastic), and steps of up to ~0.1 mm there (a limit can fall between two, far from both)."""
    model = _resume_model()
    model["ground_motion"]["components"][0]["scale"] = 10.0
    return model


@pytest.fixture
def api(tmp_path):
    data_dir = tmp_path / "data"
    data_dir.mkdir(parents=True)
    (data_dir / "worker-config.json").write_text(WorkerConfig.model_validate(
        {"box": {"specimen": COLUMN}, "mixed_mode": {"initial_stiffness": COLUMN_K.tolist()}}).model_dump_json())
    with running_app(data_dir) as api:
        api.ready()
        yield api


def _start(api, model: dict) -> int:
    created = api.post("/api/hybrid/runs", json={"model": model})
    assert created.status_code == 201, created.text
    run_id = created.json()["id"]
    started = api.post(f"/api/hybrid/runs/{run_id}/start")
    assert started.status_code == 200, started.text
    return run_id


def _wait_run(api, run_id: int, predicate, timeout_s: float = 120.0) -> dict:
    found: dict = {}

    def check():
        found.update(api.get(f"/api/hybrid/runs/{run_id}").json())
        return predicate(found)

    wait_until(check, timeout_s, 0.05, f"hybrid run {run_id}")
    return found


def _put_settings(api, document: dict) -> None:
    response = api.put("/api/settings", json=document)
    assert response.status_code == 200, response.text


def _history(api, run_id: int) -> list[dict]:
    return api.get(f"/api/hybrid/runs/{run_id}/steps", params={"limit": 1000}).json()["items"]


def _reference(api) -> list[dict]:
    run_id = _start(api, _model())
    done = _wait_run(api, run_id, lambda r: r["status"] in ("done", "failed", "halted"))
    assert done["status"] == "done", done["error"]
    api.step([0.0] * 6)                                  # the box back to the specimen's zero for the next run
    return _history(api, run_id)


def _resume_to_the_end(api, run_id: int, reference: list[dict]) -> None:
    """Resume ``run_id``; it ends done, every step once, within the control error of ``reference``."""
    resumed = api.post(f"/api/hybrid/runs/{run_id}/resume")
    assert resumed.status_code == 200, resumed.text
    finished = _wait_run(api, run_id, lambda r: r["status"] in ("done", "failed", "halted"))
    assert finished["status"] == "done", finished["error"]
    history = _history(api, run_id)
    assert [r["index"] for r in history] == list(range(1, STEPS + 1))
    d_reference = np.array([r["displacement"][0] for r in reference])
    d_resumed = np.array([r["displacement"][0] for r in history])
    assert np.abs(d_reference).max() > 20 * CONTROL_ERROR_M            # a response well above that error
    assert np.abs(d_resumed - d_reference).max() < CONTROL_ERROR_M
    assert abs(np.abs(d_resumed).max() - np.abs(d_reference).max()) < CONTROL_ERROR_M


def test_a_run_whose_worker_was_killed_halts_and_resumes_to_the_uninterrupted_result(api):
    reference = _reference(api)
    run_id = _start(api, _model())
    _wait_run(api, run_id, lambda r: r["step"] >= 30 or r["status"] != "running")
    killed = api.status()["pid"]
    os.kill(killed, signal.SIGKILL)
    halted = _wait_run(api, run_id, lambda r: r["status"] != "running")
    assert halted["status"] == "halted", halted
    k = halted["step"] + 1
    assert 30 <= halted["step"] < STEPS
    assert halted["error"] == f"step {k}: column: the site refused the step: the control worker restarted; the box holds"
    assert [r["index"] for r in _history(api, run_id)] == list(range(1, k))
    # the new worker holds after the unclean exit; the safe start again, as the Control page asks
    wait_until(lambda: api.get("/api/health").json()["worker"]["connected"] and api.status()["pid"] != killed,
               60.0, 0.1, "the restarted worker")
    state = api.status()
    assert state["phase"] == "fault" and state["pressure"] != "high"     # off: this box died with its worker
    api.ready()
    _resume_to_the_end(api, run_id, reference)


def test_a_run_whose_step_a_limit_refused_halts_and_resumes_once_an_admin_widened_it(api):
    reference = _reference(api)
    targets = np.array([r["substructures"]["column"]["target"][0] for r in reference])     # x at the box, m
    sign = np.sign(targets[np.argmax(np.abs(targets))])                  # the side of the peak
    toward_peak = sign * targets
    # the step that goes furthest beyond every target before it: the edge halfway, far from both
    beyond = np.array([toward_peak[i] - toward_peak[:i].max() for i in range(1, len(targets))])
    j = 1 + int(np.argmax(beyond))
    assert beyond[j - 1] > 4 * DEFAULT_TOLERANCE_M[0], beyond[j - 1]
    edge = sign * (toward_peak[:j].max() + 0.5 * beyond[j - 1])
    settings = api.get("/api/settings").json()
    limits = api.get("/api/settings/limits").json()
    side = "upper" if sign > 0 else "lower"
    tight = {**limits, "displacement": {**limits["displacement"],
                                         side: [edge, *limits["displacement"][side][1:]]}}
    _put_settings(api, {**settings, "limits": tight})
    run_id = _start(api, _model())
    halted = _wait_run(api, run_id, lambda r: r["status"] != "running")
    assert halted["status"] == "halted" and halted["step"] == j, halted            # step j + 1 = index j
    assert halted["error"].startswith(f"step {j + 1}: column: the site refused the step: target outside the "
                                      f"limits: x=")
    assert api.status()["phase"] == "idle"                               # nothing was sent: the box holds
    refused = api.post(f"/api/hybrid/runs/{run_id}/resume")              # the limit as it was: halted again
    assert refused.status_code == 200
    again = _wait_run(api, run_id, lambda r: r["status"] != "running")
    assert again["status"] == "halted" and again["step"] == j
    _put_settings(api, {**settings, "limits": limits})                  # widened
    _resume_to_the_end(api, run_id, reference)
