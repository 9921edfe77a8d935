"""Driving a served station over REST in tests: each box's commands, every box's safe start."""

from __future__ import annotations

import time

import httpx


def box_command(client: httpx.Client, box: str, method: str, **params):
    """A worker command to box ``box``; its result (asserts the server accepted it)."""
    response = client.post(f"/api/boxes/{box}/commands/{method}", json=params)
    assert response.status_code == 200, f"box {box} {method}: {response.status_code} {response.text}"
    return response.json()["result"]


def wait_box(client: httpx.Client, box: str, predicate, timeout_s: float = 60.0) -> dict:
    """Poll box ``box``'s status until ``predicate(status)`` holds; that status."""
    deadline = time.monotonic() + timeout_s
    status = None
    while time.monotonic() < deadline:
        status = box_command(client, box, "status")
        if predicate(status):
            return status
        time.sleep(0.1)
    raise TimeoutError(f"box {box}'s status never matched: {status}")


def ready_station(client: httpx.Client, boxes) -> None:
    """Control taken (by force if need be), every box's fault cleared, motion ended, and pressure
    brought high through each box's safe start (auto-balance, low, high)."""
    assert client.post("/api/control/claim", params={"force": "true", "reason": "test set-up"}).status_code == 200
    for box in boxes:
        status = box_command(client, box, "status")
        if status["phase"] in ("fault", "e-stop"):
            box_command(client, box, "fault_reset")
        elif status["phase"] != "idle":
            box_command(client, box, "cancel")
        status = wait_box(client, box, lambda s: s["phase"] == "idle")
        if status["pressure"] != "high":
            if status["pressure"] != "off":
                box_command(client, box, "pressure", state="off")
            box_command(client, box, "auto_balance")
            wait_box(client, box, lambda s: s["balanced"] and s["phase"] == "idle")
            box_command(client, box, "pressure", state="low")
            box_command(client, box, "pressure", state="high")
