"""Hybrid runs through the API: create, start, pause, resume, abort, the archive.

The backend runs without a worker: these models are all numerical (the backend's
box as a site is exercised in test_hybrid_resume.py). A test that must act while a
step is in progress steps the simulation through a gate it opens step by step.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker
from backend.hybrid.coordinator import HybridStepFailed, SiteStepFailed, build_simulation, run
from backend.hybrid.model_file import load_model, parse_model
from backend.services import remote_control
from backend.services.hybrid_archive import EXAMPLES_DIR

STEPS = 60
OPERATOR = ("operator1", "operator-password-1")
VIEWER = ("viewer1", "viewer-password-1")


def _model(steps: int = STEPS, pier: bool = False) -> dict:
    """The sdof-elastic example, ``steps`` long; with ``pier`` the spring is a numerical RC pier
    (hysteretic: a resume must replay its history to give the same answer)."""
    model = load_model(EXAMPLES_DIR / "hybrid" / "sdof-elastic" / "model.json").model_dump(mode="json")
    model["integrator"]["steps"] = steps
    if pier:
        model["stiffness"] = [[0.0]]
        model["ground_motion"]["components"][0]["scale"] = 40.0         # the pier yields before step 26
        model["substructures"] = [{"name": "pier", "kind": "numerical", "dofs": ["x"],
                                   "specimen": {"kind": "rc-pier", "params": {}},
                                   "mapping": {"transform": {"x": [1.0]}, "displacement_scale": 0.2,
                                               "force_scale": 25.0}}]
    return model


def _uninterrupted(document: dict) -> list[list[float]]:
    """The displacement history of the same model run in-process, start to end."""
    simulation = build_simulation(parse_model(document))
    return [record.displacement for record in run(simulation)]


class Gate:
    """Lets the run's thread take one step per permit; ``open()``, or the backend stopping,
    lets every step through."""

    def __init__(self):
        self.permits = threading.Semaphore(0)
        self.opened = threading.Event()
        self.engine = None

    def allow(self, steps: int) -> None:
        for _ in range(steps):
            self.permits.release()

    def open(self) -> None:
        self.opened.set()

    def wait(self) -> None:
        while not (self.opened.is_set() or self.engine.stopping) and not self.permits.acquire(timeout=0.05):
            pass


class GatedSimulation:
    """A coordinator whose ``step`` waits at the gate first (and may fail at one step, with
    ``failure``, as long as ``failures`` has any left: they are shared by the rebuilt runs)."""

    def __init__(self, simulation, gate: Gate, fail_at: int | None = None, failure: Exception | None = None,
                 failures: list | None = None):
        self._simulation, self._gate, self._fail_at = simulation, gate, fail_at
        self._failure, self._failures = failure, failures

    def step(self):
        self._gate.wait()
        if self._simulation.index + 1 == self._fail_at and self._failures:
            self._failures.pop()
            raise self._failure
        return self._simulation.step()

    def __getattr__(self, name):
        return getattr(self._simulation, name)


def _gated(app, gate: Gate, fail_at: int | None = None, failure: Exception | None = None, times: int = 1000) -> None:
    gate.engine = app.state.hybrid_runs
    failure = failure or SiteStepFailed("pier: the site refused the step: target outside the limits")
    failures = [failure] * times
    gate.engine.build = lambda model, sites: GatedSimulation(build_simulation(model, sites), gate, fail_at,
                                                             failure, failures)


class Client:
    """The TestClient with a session per user (made unless ``new_users`` is false), the
    admin holding control."""

    def __init__(self, http, new_users: bool = True):
        self.http = http
        self.tokens = {"admin": self._login("admin", ADMIN_PASSWORD)}
        for (name, password), role in ((OPERATOR, "operator"), (VIEWER, "viewer")):
            if new_users:
                response = self.post("/api/users", json={"username": name, "password": password, "role": role})
                assert response.status_code == 201, response.text
            self.tokens[name] = self._login(name, password)
        assert self.post("/api/control/claim").status_code == 200

    def _login(self, name: str, password: str) -> str:
        response = self.http.post("/api/auth/login", json={"username": name, "password": password})
        self.http.cookies.clear()
        return response.json()["token"]

    def get(self, path, who="admin", **kwargs):
        return self.http.get(path, headers={"Authorization": f"Bearer {self.tokens[who]}"}, **kwargs)

    def post(self, path, who="admin", **kwargs):
        return self.http.post(path, headers={"Authorization": f"Bearer {self.tokens[who]}"}, **kwargs)

    def create(self, document: dict) -> dict:
        response = self.post("/api/hybrid/runs", json={"model": document})
        assert response.status_code == 201, response.text
        return response.json()

    def act(self, run_id: int, action: str, expect: int = 200) -> dict:
        response = self.post(f"/api/hybrid/runs/{run_id}/{action}")
        assert response.status_code == expect, response.text
        return response.json()

    def run(self, run_id: int) -> dict:
        return self.get(f"/api/hybrid/runs/{run_id}").json()

    def wait(self, run_id: int, predicate, timeout_s: float = 60.0) -> dict:
        from api_fixtures import wait_until

        found = {}

        def check():
            found.update(self.run(run_id))
            return predicate(found)

        wait_until(check, timeout_s, 0.02, f"hybrid run {run_id}")
        return found

    def steps(self, run_id: int) -> list[dict]:
        items, after = [], None
        while True:
            params = {"limit": 25} if after is None else {"limit": 25, "after": after}
            page = self.get(f"/api/hybrid/runs/{run_id}/steps", params=params).json()
            items += page["items"]
            if not page["items"]:
                return items
            after = page["next"]

    def events(self, kind: str | None = None) -> list[dict]:
        return self.get("/api/events", params={} if kind is None else {"kind": kind}).json()


@pytest.fixture
def app_client(tmp_path):
    with app_without_worker(tmp_path / "data") as http:
        yield http.app, Client(http)


def test_the_examples_come_with_their_records_resolved(app_client):
    _, client = app_client
    examples = {e["name"]: e for e in client.get("/api/hybrid/examples", "viewer1").json()}
    assert {"sdof-elastic", "sdof-experimental"} <= set(examples)
    example = examples["sdof-elastic"]
    assert example["description"] == example["model"]["description"]
    record = Path(example["model"]["ground_motion"]["components"][0]["file"])
    assert record.is_absolute() and record.is_file()


def test_a_run_goes_to_its_end_and_every_step_is_archived(app_client):
    _, client = app_client
    document = _model()
    created = client.create(document)
    assert created["status"] == "created" and created["step"] == 0
    assert (created["total_steps"], created["dt_s"], created["dofs"]) == (STEPS, 0.01, ["x"])
    assert created["started_at"] is None and created["eta_s"] is None
    started = client.act(created["id"], "start")
    assert started["status"] in ("running", "done")
    done = client.wait(created["id"], lambda r: r["status"] == "done")
    assert done["step"] == STEPS and done["ended_at"] is not None and done["error"] is None
    records = client.steps(created["id"])
    assert [r["index"] for r in records] == list(range(1, STEPS + 1))
    np.testing.assert_allclose([r["displacement"] for r in records], _uninterrupted(document), rtol=0, atol=1e-15)
    saved = client.get(f"/api/hybrid/runs/{created['id']}/model", "viewer1").json()
    assert saved == parse_model(document).model_dump(mode="json")
    listed = client.get("/api/hybrid/runs", "viewer1").json()
    assert [r["id"] for r in listed] == [created["id"]]
    assert {"hybrid-create", "hybrid-start", "hybrid-done"} <= {e["kind"] for e in client.events()}


def test_the_steps_page_from_an_index(app_client):
    _, client = app_client
    run_id = client.create(_model(steps=12))["id"]
    client.act(run_id, "start")
    client.wait(run_id, lambda r: r["status"] == "done")
    page = client.get(f"/api/hybrid/runs/{run_id}/steps", params={"after": 4, "limit": 5}).json()
    assert [r["index"] for r in page["items"]] == [5, 6, 7, 8, 9] and page["next"] == 9
    last = client.get(f"/api/hybrid/runs/{run_id}/steps", params={"after": 12}).json()
    assert last == {"items": [], "next": 12}


def test_an_invalid_model_is_refused_with_the_reason_and_nothing_is_created(app_client):
    _, client = app_client
    wrong_mass = {**_model(), "mass": [6333.0, 1.0]}
    response = client.post("/api/hybrid/runs", json={"model": wrong_mass})
    assert response.status_code == 422 and "mass must be 1 values" in response.json()["detail"]
    unknown_key = {**_model(), "masses": [1.0]}
    response = client.post("/api/hybrid/runs", json={"model": unknown_key})
    assert response.status_code == 422 and "masses: unknown key" in response.json()["detail"]
    assert client.get("/api/hybrid/runs").json() == []


@pytest.mark.parametrize("file", ["/etc/passwd", "../../../../../../etc/hostname", "~/../../etc/passwd",
                                  "~root/.profile", "~/../etc/shadow"])
@pytest.mark.parametrize("file_format", ["at2", "two-column"])
def test_records_are_read_only_from_the_examples_and_the_data_folder(app_client, file, file_format):
    _, client = app_client
    document = _model()
    document["ground_motion"]["components"][0].update(file=file, format=file_format)
    response = client.post("/api/hybrid/runs", json={"model": document})
    assert response.status_code == 422
    detail = response.json()["detail"]
    assert detail.startswith("ground_motion.components[0].file: records are read only from")
    assert "root" not in detail and "/etc" not in detail      # names the parameter, nothing of the file
    assert client.get("/api/hybrid/runs").json() == []


@pytest.mark.parametrize(("file_format", "text", "line"), [
    ("two-column", "0.0 0.1\nsecret words here\n", "line 2"),
    ("at2", "header\nheader\nheader\nNPTS= 2, DT= 0.01 SEC\n0.1 secret\n", "line 5")])
def test_a_record_that_does_not_read_is_refused_without_quoting_it(app_client, file_format, text, line):
    app, client = app_client
    folder = Path(app.state.settings.data_dir) / "ground-motions"
    folder.mkdir()
    (folder / "notes.txt").write_text(text)
    document = _model()
    document["ground_motion"]["components"][0].update(file="notes.txt", format=file_format)
    response = client.post("/api/hybrid/runs", json={"model": document})
    assert response.status_code == 422
    assert "secret" not in response.json()["detail"] and line in response.json()["detail"]


def test_a_record_in_the_data_folder_is_found_by_its_name(app_client, tmp_path):
    app, client = app_client
    folder = Path(app.state.settings.data_dir) / "ground-motions"
    folder.mkdir()
    (folder / "pulse.txt").write_text("".join(f"{0.01 * k:.2f} {0.1 if k < 5 else 0.0}\n" for k in range(100)))
    document = _model(steps=20)
    document["ground_motion"]["components"][0].update(file="pulse.txt", format="two-column")
    created = client.create(document)
    assert created["total_steps"] == 20


def test_viewers_read_and_actions_need_control(app_client):
    _, client = app_client
    run_id = client.create(_model())["id"]
    assert client.get(f"/api/hybrid/runs/{run_id}", "viewer1").status_code == 200
    for action in ("start", "pause", "resume", "abort"):
        assert client.post(f"/api/hybrid/runs/{run_id}/{action}", "viewer1").status_code == 403
        response = client.post(f"/api/hybrid/runs/{run_id}/{action}", "operator1")
        assert response.status_code == 409 and "does not hold control" in response.json()["detail"]
    assert client.post("/api/hybrid/runs", "operator1", json={"model": _model()}).status_code == 409
    assert client.run(run_id)["status"] == "created"


def test_actions_the_status_does_not_allow_are_refused(app_client):
    _, client = app_client
    run_id = client.create(_model(steps=5))["id"]
    for action in ("pause", "resume"):
        assert "created" in client.act(run_id, action, expect=409)["detail"]
    client.act(run_id, "start")
    client.wait(run_id, lambda r: r["status"] == "done")
    for action in ("start", "pause", "resume", "abort"):
        client.act(run_id, action, expect=409)
    assert client.post("/api/hybrid/runs/999/start").status_code == 404


def test_pause_finishes_the_step_in_progress_then_holds_and_resume_goes_on(app_client):
    app, client = app_client
    gate = Gate()
    _gated(app, gate)
    document = _model(pier=True)
    run_id = client.create(document)["id"]
    client.act(run_id, "start")
    gate.allow(10)
    client.wait(run_id, lambda r: r["step"] == 10)
    assert client.act(run_id, "pause")["status"] == "running"       # step 11 is in progress
    gate.allow(1)
    paused = client.wait(run_id, lambda r: r["status"] == "paused")
    assert paused["step"] == 11 and paused["eta_s"] is None
    gate.allow(5)                                                    # a paused run takes no step
    assert client.run(run_id)["step"] == 11
    client.act(run_id, "resume")
    gate.open()
    client.wait(run_id, lambda r: r["status"] == "done")
    records = client.steps(run_id)
    np.testing.assert_allclose([r["displacement"] for r in records], _uninterrupted(document), rtol=0, atol=1e-15)
    assert {"hybrid-pause", "hybrid-paused", "hybrid-resume"} <= {e["kind"] for e in client.events()}


def test_the_progress_while_it_runs(app_client):
    app, client = app_client
    gate = Gate()
    _gated(app, gate)
    run_id = client.create(_model())["id"]
    client.act(run_id, "start")
    gate.allow(8)
    running = client.wait(run_id, lambda r: r["step"] == 8)
    assert running["steps_per_s"] > 0
    assert running["eta_s"] == pytest.approx((STEPS - 8) / running["steps_per_s"])
    client.act(run_id, "abort")
    gate.open()
    client.wait(run_id, lambda r: r["status"] == "aborted")


def test_abort_ends_the_run_and_only_one_runs_at_a_time(app_client):
    app, client = app_client
    gate = Gate()
    _gated(app, gate)
    first = client.create(_model())["id"]
    second = client.create(_model())["id"]
    client.act(first, "start")
    gate.allow(3)
    client.wait(first, lambda r: r["step"] == 3)
    assert "only one hybrid run at a time" in client.act(second, "start", expect=409)["detail"]
    client.act(first, "abort")
    gate.allow(1)                                                    # the step in progress ends
    aborted = client.wait(first, lambda r: r["status"] == "aborted")
    assert aborted["step"] == 4 and aborted["ended_at"] is not None
    gate.allow(5)
    assert client.run(first)["step"] == 4
    for action in ("start", "pause", "resume", "abort"):
        client.act(first, action, expect=409)
    gate.open()
    client.act(second, "start")                                      # the box is free again
    client.wait(second, lambda r: r["status"] == "done")
    assert client.act(client.create(_model())["id"], "abort")["status"] == "aborted"   # never started


def test_a_step_a_site_refused_halts_the_run_and_it_resumes_to_the_same_result(app_client):
    app, client = app_client
    gate = Gate()
    gate.open()
    _gated(app, gate, fail_at=7, times=1)                 # the cause fixed before the resume
    document = _model(pier=True)
    run_id = client.create(document)["id"]
    client.act(run_id, "start")
    halted = client.wait(run_id, lambda r: r["status"] not in ("created", "running"))
    assert halted["status"] == "halted"                   # was failed, for good: resume answered 409
    assert halted["step"] == 6 and halted["ended_at"] is None
    assert halted["error"] == "step 7: pier: the site refused the step: target outside the limits"
    assert [r["index"] for r in client.steps(run_id)] == list(range(1, 7))      # nothing of step 7
    assert client.events("hybrid-halted")[0]["data"]["error"] == halted["error"]
    assert client.act(run_id, "resume")["error"] is None
    client.wait(run_id, lambda r: r["status"] == "done")
    records = client.steps(run_id)
    assert [r["index"] for r in records] == list(range(1, STEPS + 1))
    np.testing.assert_allclose([r["displacement"] for r in records], _uninterrupted(document), rtol=0, atol=1e-15)


def test_a_halted_run_halts_again_while_the_cause_lasts_and_can_be_aborted(app_client):
    app, client = app_client
    gate = Gate()
    gate.open()
    _gated(app, gate, fail_at=7)
    run_id = client.create(_model())["id"]
    client.act(run_id, "start")
    client.wait(run_id, lambda r: r["status"] == "halted")
    client.act(run_id, "resume")
    again = client.wait(run_id, lambda r: r["status"] == "halted" and len(client.events("hybrid-halted")) == 2)
    assert again["step"] == 6 and again["error"].startswith("step 7: ")
    assert client.act(run_id, "abort")["status"] == "aborted"
    client.act(run_id, "resume", expect=409)


def test_a_step_a_numerical_substructure_failed_is_final(app_client):
    app, client = app_client
    gate = Gate()
    gate.open()
    _gated(app, gate, fail_at=7, failure=HybridStepFailed("pier: held loads not met after 20 iterations"))
    run_id = client.create(_model())["id"]
    client.act(run_id, "start")
    failed = client.wait(run_id, lambda r: r["status"] == "failed")
    assert failed["step"] == 6 and failed["error"] == "step 7: pier: held loads not met after 20 iterations"
    assert "failed: resume needs it paused or interrupted or halted" in client.act(run_id, "resume", expect=409)["detail"]
    assert client.events("hybrid-failed")[0]["data"]["error"] == failed["error"]


def test_a_run_the_backend_stopped_resumes_to_the_same_result(tmp_path):
    data_dir = tmp_path / "data"
    document = _model(pier=True)
    gate = Gate()
    with app_without_worker(data_dir) as http:
        client = Client(http)
        _gated(http.app, gate)
        run_id = client.create(document)["id"]
        client.act(run_id, "start")
        gate.allow(25)
        client.wait(run_id, lambda r: r["step"] == 25)
    # the backend stopped with step 26 waiting: it went through, then the run held
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        stopped = client.run(run_id)
        assert stopped["status"] == "interrupted" and stopped["step"] == 26
        assert stopped["error"] == "the backend stopped during the run"
        client.act(run_id, "resume")
        client.wait(run_id, lambda r: r["status"] == "done")
        records = client.steps(run_id)
    assert [r["index"] for r in records] == list(range(1, STEPS + 1))
    # the pier's hysteresis came back from the replayed history: the same answer to round-off
    np.testing.assert_allclose([r["displacement"] for r in records], _uninterrupted(document), rtol=0, atol=1e-15)


def test_a_run_left_running_by_a_dead_backend_is_interrupted_on_start(tmp_path):
    data_dir = tmp_path / "data"
    with app_without_worker(data_dir) as http:
        client = Client(http)
        run_id = client.create(_model())["id"]
    # what a kill -9 leaves: the status still running (written straight into the file)
    import sqlite3

    with sqlite3.connect(data_dir / "lbcb-om.sqlite3") as db:
        db.execute("UPDATE hybrid_runs SET status = 'running' WHERE id = ?", (run_id,))
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        assert client.run(run_id)["status"] == "interrupted"
        event = client.events("hybrid-interrupted")[0]
        assert json.dumps(event["data"]["hybrid_run"]) == str(run_id)


# ---- the backend's box as a site ----------------------------------------------------------------
class FakeBox:
    """A site that asks ``withdrawn`` before each step and, while ``release`` is clear, keeps
    the step going (``waiting`` set) asking it again, as the backend's LocalSite does; a
    spring of ``stiffness`` N/m along x."""

    def __init__(self, withdrawn, stiffness: float = 1.0e6, reported: float | None = None):
        self.withdrawn, self.k = withdrawn, stiffness
        self.reported = stiffness if reported is None else reported        # what stiffness() says
        self.release, self.waiting = threading.Event(), threading.Event()
        self.release.set()
        self.held: list[str] = []
        self.targets: list[list[float]] = []

    def step(self, target, modes):
        from backend.gateway.remote_box import RemoteRefused, StepResult

        self.targets.append(list(target))
        while True:
            reason = self.withdrawn()
            if reason is not None:
                self.held.append(reason)
                raise RemoteRefused(f"the step did not end ({reason}); the box holds")
            if self.release.is_set():
                return StepResult(measured=list(target), loads=[self.k * target[0], 0, 0, 0, 0, 0], converged=True)
            self.waiting.set()
            time.sleep(0.01)

    def stiffness(self):
        return np.diag([self.reported, 1, 1, 1, 1, 1]).tolist()

    def close(self):
        pass


def _local_model(steps: int = STEPS) -> dict:
    model = _model(steps)
    model["stiffness"] = [[0.0]]
    model["substructures"] = [{"name": "column", "kind": "experimental", "dofs": ["x"], "site": {"kind": "local"},
                               "mapping": {"transform": {"x": [1.0]}}}]
    return model


def _fake_boxes(app, reported: float | None = None) -> list[FakeBox]:
    boxes = []

    def sites_for(withdrawn):
        def factory(site, substructure):
            boxes.append(FakeBox(withdrawn, reported=reported))
            return boxes[-1]
        return factory

    app.state.hybrid_runs.sites_for = sites_for
    return boxes


def test_abort_holds_the_box_in_the_step_in_progress(app_client):
    app, client = app_client
    boxes = _fake_boxes(app)
    run_id = client.create(_local_model())["id"]
    client.act(run_id, "start")
    boxes[0].release.clear()                                          # a step that takes its time
    assert boxes[0].waiting.wait(10)
    client.act(run_id, "abort")
    aborted = client.wait(run_id, lambda r: r["status"] == "aborted")
    assert boxes[0].held == ["the hybrid run was aborted"]
    assert [r["index"] for r in client.steps(run_id)] == list(range(1, aborted["step"] + 1))


def test_a_run_on_the_box_halts_when_its_operator_loses_control_and_resumes_from_the_box(app_client):
    app, client = app_client
    boxes = _fake_boxes(app)
    run_id = client.create(_local_model(steps=200))["id"]
    client.act(run_id, "start")
    boxes[0].release.clear()
    assert boxes[0].waiting.wait(10)
    assert client.post("/api/control/release").status_code == 200
    halted = client.wait(run_id, lambda r: r["status"] != "running")
    assert halted["status"] == "halted" and "no longer holds control" in halted["error"] and halted["step"] < 200
    assert halted["error"].startswith(f"step {halted['step'] + 1}: column: ")
    assert boxes[0].held == ["the operator who started the hybrid run no longer holds control"]
    assert client.post("/api/control/claim").status_code == 200
    client.act(run_id, "resume")
    client.wait(run_id, lambda r: r["status"] == "done")
    # the rebuilt run's site went back first to where the last committed step left the box
    last = client.steps(run_id)[halted["step"] - 1]
    assert boxes[1].targets[0] == pytest.approx(last["substructures"]["column"]["target"], abs=1e-15)
    assert len(boxes[1].targets) == 200 - halted["step"] + 1


def test_a_local_site_uses_the_workers_mixed_mode_settings(app_client):
    _, client = app_client
    model = _local_model()
    model["substructures"][0]["mixed_mode"] = {}
    response = client.post("/api/hybrid/runs", json={"model": model})
    assert response.status_code == 422 and "not mixed_mode" in response.json()["detail"]


class FakeWorker:
    """The worker as LocalSite sees it (its command socket and its shared-memory snapshot):
    once a step is sent, the snapshots show ``phases``, then idle; ``ended_early``: they count
    the step as ended early (a trip, a cancel)."""

    connected = True

    def __init__(self, phases=(), ended_early: bool = False):
        self.phases, self.ended_early, self.calls, self.stepping = list(phases), ended_early, [], False

    def call(self, method, params, while_waiting=None):
        if while_waiting is not None:
            while_waiting()
        self.calls.append((method, params))
        if method == "step":
            self.stepping = True
            return {"started": "step", "time": 1.0, "interruptions": 0}
        return {}

    def snapshot(self, names=None):
        from control_worker.worker.service import PHASES

        phase = self.phases.pop(0) if self.stepping and self.phases else "idle"
        return {"time": 1.0, "phase": PHASES.index(phase), "interruptions": int(self.ended_early and self.stepping),
                "cartesian_target": np.zeros(6),
                "measured_displacement": [1e-4, 0, 0, 0, 0, 0], "measured_load": [300.0, 0, 0, 0, 0, 0],
                "stiffness": np.zeros(36), "held_displacement": np.zeros(6), "held_load": np.zeros(6),
                "held_time": 0.0, "held_averaged": 0}          # no step recorded since the start

    def sent(self) -> list[str]:
        return [method for method, _ in self.calls]


def _local_site(phases=(), ended_early: bool = False, withdrawn=lambda: None):
    from types import SimpleNamespace

    from backend.services.hybrid_local_site import LocalSite
    from backend.services.remote_control import RemoteControl
    from control_worker.worker.config import WorkerConfig

    worker = FakeWorker(phases, ended_early)
    state = SimpleNamespace(remote_control=RemoteControl(enabled=False, token="t"), worker_config=WorkerConfig(),
                            bridge=worker, telemetry=SimpleNamespace(reader=lambda: worker))
    return LocalSite(state, {"ramp_time_s": 0.05}, withdrawn), state


def test_the_local_site_sends_a_checked_step_and_answers_once_the_worker_is_idle():
    site, state = _local_site(phases=["ramp", "hold"])
    result = site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert (result.measured[0], result.loads[0], result.converged) == (1e-4, 300.0, True)
    assert state.bridge.sent() == ["step"]
    steps = [params for method, params in state.bridge.calls if method == "step"]
    assert steps == [{"target": [1e-4, 0, 0, 0, 0, 0], "load_axes": [], "settings": {"ramp_time_s": 0.05}}]
    z_held = site.step([1e-4, 0, -500.0, 0, 0, 0], ["displacement", "displacement", "load"] + ["displacement"] * 3)
    steps = [params for method, params in state.bridge.calls if method == "step"]
    assert z_held.converged and steps[-1]["load_axes"] == ["z"]


def test_a_step_the_worker_ended_early_is_not_converged():
    site, _ = _local_site(phases=["ramp"], ended_early=True)
    assert site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6).converged is False


def test_the_local_site_refuses_before_sending_anything():
    from backend.gateway.remote_box import RemoteRefused

    site, state = _local_site()
    with pytest.raises(RemoteRefused, match="outside the limits"):
        site.step([0.5, 0, 0, 0, 0, 0], ["displacement"] * 6)            # 0.5 m: beyond the x band
    state.remote_control.holder = ("10.0.0.2", "s1")
    with pytest.raises(RemoteRefused, match="a remote coordinator holds the box"):
        site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert state.bridge.sent() == []


def test_a_withdrawn_step_holds_the_box():
    from backend.gateway.remote_box import RemoteRefused

    asked = iter([None, None, "the hybrid run was aborted"])
    site, state = _local_site(phases=["ramp"] * 100, withdrawn=lambda: next(asked))
    with pytest.raises(RemoteRefused, match="the hybrid run was aborted"):
        site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert state.bridge.sent() == ["step", "cancel"]                      # cancel: the worker holds


def test_a_paused_run_stays_paused_across_a_restart_and_resumes_from_the_archive(tmp_path):
    data_dir = tmp_path / "data"
    document = _model(pier=True)
    gate = Gate()
    with app_without_worker(data_dir) as http:
        client = Client(http)
        _gated(http.app, gate)
        run_id = client.create(document)["id"]
        client.act(run_id, "start")
        gate.allow(30)
        client.wait(run_id, lambda r: r["step"] == 30)
        client.act(run_id, "pause")
        gate.allow(1)
        client.wait(run_id, lambda r: r["status"] == "paused")
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        assert client.run(run_id)["status"] == "paused" and client.run(run_id)["step"] == 31
        client.act(run_id, "resume")
        client.wait(run_id, lambda r: r["status"] == "done")
        records = client.steps(run_id)
    np.testing.assert_allclose([r["displacement"] for r in records], _uninterrupted(document), rtol=0, atol=1e-15)


def test_a_resumed_run_on_the_box_keeps_the_stiffness_it_started_with(tmp_path):
    data_dir = tmp_path / "data"
    document = _local_model()
    with app_without_worker(data_dir) as http:
        client = Client(http)
        boxes = _fake_boxes(http.app)
        run_id = client.create(document)["id"]
        client.act(run_id, "start")
        saved = client.get(f"/api/hybrid/runs/{run_id}/model").json()
        assert saved["substructures"][0]["initial_stiffness"] == boxes[0].stiffness()      # K^I as run
        client.wait(run_id, lambda r: r["step"] >= 10)
        boxes[0].release.clear()
        assert boxes[0].waiting.wait(10)
    # the backend stopped mid-step: the step withdrawn, the run interrupted
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        stopped = client.run(run_id)
        assert stopped["status"] == "interrupted" and "the backend is stopping" in stopped["error"]
        _fake_boxes(http.app, reported=2.0e6)                     # the box's Jacobian moved on meanwhile
        client.act(run_id, "resume")
        client.wait(run_id, lambda r: r["status"] == "done")
        records = client.steps(run_id)
    reference = build_simulation(parse_model(document), lambda site, sub: FakeBox(lambda: None))
    np.testing.assert_allclose([r["displacement"] for r in records], [r.displacement for r in run(reference)],
                               rtol=0, atol=1e-15)


def test_a_run_on_a_simulated_box_in_the_backend_does_not_resume_without_it(tmp_path):
    import sqlite3

    data_dir = tmp_path / "data"
    model = _local_model()
    model["substructures"][0]["site"] = {"kind": "simulated", "specimen": {"kind": "linear-beam-column"}}
    with app_without_worker(data_dir) as http:
        run_id = Client(http).create(model)["id"]
    with sqlite3.connect(data_dir / "lbcb-om.sqlite3") as db:
        db.execute("UPDATE hybrid_runs SET status = 'interrupted' WHERE id = ?", (run_id,))
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        refused = client.act(run_id, "resume", expect=409)
        assert "the simulated box of column ended with the backend" in refused["detail"]
        assert client.run(run_id)["status"] == "interrupted"


def test_a_stored_state_that_does_not_fit_is_refused_and_nothing_changes(tmp_path):
    import sqlite3

    data_dir = tmp_path / "data"
    with app_without_worker(data_dir) as http:
        run_id = Client(http).create(_model())["id"]
    with sqlite3.connect(data_dir / "lbcb-om.sqlite3") as db:
        db.execute("UPDATE hybrid_runs SET status = 'interrupted', step = 5, state = ? WHERE id = ?",
                   (json.dumps({"index": 5, "d": [0.0]}), run_id))
    with app_without_worker(data_dir) as http:
        client = Client(http, new_users=False)
        refused = client.act(run_id, "resume", expect=409)
        assert "cannot resume" in refused["detail"] and "index, d, v, a, r and f_n" in refused["detail"]
        assert client.run(run_id)["status"] == "interrupted"
        assert client.act(run_id, "abort")["status"] == "aborted"


def test_a_remote_session_is_refused_while_a_hybrid_run_drives_the_box(app_client):
    """One controller at a time: while a hybrid run on the backend's box is running or
    paused, the gateway cannot open a session (its steps would interleave with the run's)."""
    app, client = app_client
    boxes = _fake_boxes(app)
    remote = app.state.remote_control
    remote.enabled = True
    run_id = client.create(_local_model(steps=2000))["id"]
    client.act(run_id, "start")
    boxes[0].release.clear()
    assert boxes[0].waiting.wait(10)
    with app.state.sessionmaker() as session, pytest.raises(remote_control.RemoteRefused, match=f"hybrid run {run_id}"):
        remote_control.open_session(app.state, session, "127.0.0.1:5000", "coordinator")   # the gateway link's open
    assert remote.holder is None
    client.act(run_id, "abort")
    client.wait(run_id, lambda r: r["status"] == "aborted")
    with app.state.sessionmaker() as session:
        assert remote_control.open_session(app.state, session, "127.0.0.1:5000", "coordinator") == {"opened": True}


def test_the_box_run_is_answered_at_once_while_a_start_builds_its_sites(app_client):
    """A site that is this station's own gateway opens a remote session while ``start`` holds the
    engine's lock; that opening asks ``local_box_run``, which must not wait for the lock."""
    app, client = app_client
    engine = app.state.hybrid_runs
    building, go_on = threading.Event(), threading.Event()

    def sites_for(withdrawn):
        def factory(site, substructure):
            building.set()
            assert go_on.wait(60)
            return FakeBox(withdrawn)
        return factory

    engine.sites_for = sites_for
    run_id = client.create(_local_model(steps=20))["id"]
    starting = threading.Thread(target=client.act, args=(run_id, "start"))
    starting.start()
    try:
        assert building.wait(30)
        answered: list = []
        asking = threading.Thread(target=lambda: answered.append(engine.local_box_run()))
        asking.start()
        asking.join(10)                             # the build waits 60 s: a wait on the lock shows
        assert answered == [run_id]                 # the starting run drives the box: a session is refused
    finally:
        go_on.set()
        starting.join(30)
    client.wait(run_id, lambda r: r["status"] == "done")
    assert engine.local_box_run() is None


class ClosedReader:
    """A reader the telemetry hub closed (it re-attached meanwhile)."""

    def snapshot(self, names=None):
        from control_worker.worker.shared_state import ReaderClosedError

        raise ReaderClosedError("the reader is closed")


class Hub:
    """The telemetry hub as LocalSite sees it: ``reader()`` hands out ``readers`` in turn, then the last."""

    def __init__(self, *readers):
        self.readers, self.asked = list(readers), 0

    def reader(self):
        self.asked += 1
        return self.readers.pop(0) if len(self.readers) > 1 else self.readers[0]


class Supervisor:
    """The worker supervisor as LocalSite sees it: its worker's pid and state."""

    def __init__(self, pid: int = 100):
        self.pid, self.state = pid, "running"


def test_a_read_from_a_reader_the_hub_closed_is_made_once_more_from_its_new_reader():
    site, state = _local_site(phases=["ramp", "hold"])
    worker = state.bridge
    state.telemetry = Hub(ClosedReader(), worker, ClosedReader(), worker)       # closed under check, under wait
    state.supervisor = Supervisor()
    result = site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert result.converged and worker.sent() == ["step"]


def test_a_step_during_which_the_worker_restarted_is_refused_and_the_box_holds():
    from backend.gateway.remote_box import RemoteRefused

    supervisor = Supervisor()

    def restart():                                  # killed mid-step; the supervisor starts a new one
        supervisor.pid = 101
        return "ramp"

    phases = ["ramp", "ramp"]
    site, state = _local_site(phases=phases)
    state.supervisor = supervisor
    original = state.bridge.snapshot

    def snapshot(names=None):
        if state.bridge.stepping and phases:
            restart()
        return original(names)

    state.bridge.snapshot = snapshot
    with pytest.raises(RemoteRefused) as refused:
        site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert refused.value.reason == "the control worker restarted; the box holds"
    assert state.bridge.sent() == ["step", "cancel"]                       # the new worker told to hold


def test_a_reader_closed_again_after_the_re_attach_fails_the_step_in_words():
    from backend.gateway.remote_box import RemoteRefused

    site, state = _local_site()
    state.telemetry = Hub(ClosedReader())
    state.supervisor = Supervisor()
    with pytest.raises(RemoteRefused) as refused:
        site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert refused.value.reason.startswith("the control worker restarted or stalled")
    assert state.bridge.sent() == []                                        # refused before the step went


def test_without_a_supervisor_a_re_attach_under_the_step_counts_as_a_restart():
    from backend.gateway.remote_box import RemoteRefused

    site, state = _local_site(phases=["ramp", "hold"])
    worker = state.bridge

    class Reattached:                              # the hub's new reader, on another worker's segment
        def snapshot(self, names=None):
            return worker.snapshot(names)

    state.telemetry = Hub(worker, worker, Reattached())          # check, first wait, then re-attached
    with pytest.raises(RemoteRefused) as refused:
        site.step([1e-4, 0, 0, 0, 0, 0], ["displacement"] * 6)
    assert refused.value.reason == "the control worker restarted; the box holds"
