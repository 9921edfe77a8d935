"""Driving the served box over REST for the browser tests: control, the safe start
(auto-balance, pressure low then high) and ramp-hold steps, whatever state earlier
tests left it in."""

from __future__ import annotations

import time

import httpx

SHORT = {"ramp_time_s": 0.5, "hold_time_s": 0.3}     # a quick ramp-hold step (s)


def command(client: httpx.Client, method: str, **params):
    """A worker command; its result (asserts the server accepted it)."""
    response = client.post(f"/api/commands/{method}", json=params)
    assert response.status_code == 200, f"{method}: {response.status_code} {response.text}"
    return response.json()["result"]


def wait_until(predicate, timeout_s: float, message: str):
    """Poll ``predicate`` every 0.2 s until it returns something truthy: that value, or AssertionError."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {message}")


def wait_status(client: httpx.Client, predicate, timeout_s: float = 60.0) -> dict:
    """Poll the worker status until ``predicate(status)`` holds."""
    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        status = command(client, "status")
        if predicate(status):
            return status
        time.sleep(0.1)
    raise TimeoutError(f"worker status never matched: {status}")


def ready_to_move(client: httpx.Client) -> None:
    """Take control (the admin takes over if need be), clear a fault, and bring pressure high
    through the safe start when it is not high already."""
    assert client.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
    status = command(client, "status")
    if status["phase"] == "fault":
        command(client, "fault_reset")
    if status["phase"] not in ("idle", "fault"):
        command(client, "cancel")
    wait_status(client, lambda s: s["phase"] == "idle")
    if status["pressure"] != "high":
        if status["pressure"] != "off":
            command(client, "pressure", state="off")
        command(client, "auto_balance")
        wait_status(client, lambda s: s["balanced"] and s["phase"] == "idle")
        command(client, "pressure", state="low")
        command(client, "pressure", state="high")


def step_to(client: httpx.Client, target: list[float], load_axes: tuple[str, ...] = ()) -> None:
    """One ramp-hold step to ``target`` (x, y, z m; rx, ry, rz rad; on ``load_axes``, e.g.
    ``("z",)``, the load instead: N, N·m), mixed mode when there are load axes; waited for."""
    command(client, "step", target=target, load_axes=list(load_axes), settings=SHORT)
    wait_status(client, lambda s: s["phase"] == "idle")


def measure_stiffness(client: httpx.Client) -> dict:
    """The stiffness probe about the present pose (short ramps), waited for: mixed mode's
    first K (a mixed step is refused until the box has one); the worker's stiffness_status."""
    command(client, "measure_stiffness", ramp={"ramp_time_s": 0.2, "hold_time_s": 0.1, "tolerance_m": [3e-6] * 6})
    wait_status(client, lambda s: s["phase"] == "idle", timeout_s=120.0)
    return command(client, "stiffness_status")


def release_the_box(client: httpx.Client) -> None:
    """What every browser test starts from: nothing moving, no fault, nobody in
    control (the admin takes control to get there, then releases it)."""
    assert client.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
    status = command(client, "status")
    if status["phase"] not in ("idle", "fault", "e-stop"):
        command(client, "cancel")
        wait_status(client, lambda s: s["phase"] in ("idle", "fault", "e-stop"))
    if command(client, "status")["phase"] in ("fault", "e-stop"):
        command(client, "fault_reset")
    assert client.post("/api/control/release").status_code == 200


def recorded_run(client: httpx.Client, targets_x_m, run_fields: dict, closed_by: str) -> int:
    """A closed run of one displacement step in x to each of ``targets_x_m`` (m), its steps
    stored; its id. A run an earlier test left open is closed first, saying ``closed_by``."""
    ready_to_move(client)
    newest = client.get("/api/runs", params={"limit": 1}).json()
    if newest and newest[0]["stopped_at"] is None:
        client.post("/api/runs/stop", json={"exit_status": "aborted", "reason": f"closed by {closed_by}"})
    run = client.post("/api/runs", json=run_fields)
    assert run.status_code == 201, run.text
    run_id = run.json()["id"]
    try:
        for x in targets_x_m:
            step_to(client, [x, 0, 0, 0, 0, 0])
        wait_until(lambda: client.get(f"/api/runs/{run_id}/steps", params={"limit": 1}).json()["total"]
                   >= len(targets_x_m), 20.0, "the steps to be stored")
    finally:
        client.post("/api/runs/stop", json={"exit_status": "success"})
        client.post("/api/control/release")
    return run_id
