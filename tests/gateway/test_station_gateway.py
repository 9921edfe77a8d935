"""Both protocols through the gateway process against a served two-box station.

``lbcb-om serve --clock virtual --remote-control --station FILE`` with boxes A and B (each
its own worker and aluminium column, App. B.2), the binary mapping on box B:

- text: ``MDL-00-01:LBCB1`` and ``MDL-00-01:LBCB2`` are boxes A and B; one proposal moves
  both, each box lands on its own target, a box the station lacks is refused;
- binary: a genericClient-style session steps box B only (its mapping's ``box``);
- one remote session holds the whole station: a second one, on either protocol, is refused.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from binary_client import BinaryClient
from fakes import LineClient

from backend.gateway import binary_protocol

PASSWORD = "station-gateway-admin-password"
#: The boxes' displacement control error: each step converges within the x tolerance (20 µm).
TOLERANCE_M = 2.0e-5
MOVE_M = 2.0e-4
HEARTBEAT_TIMEOUT_S = 10.0      # a loaded machine can starve the backend's heartbeat for seconds


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            found = predicate()
            if found:
                return found
        except (httpx.HTTPError, OSError, KeyError):
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{what} never held")


def _station_document() -> dict:
    from control_worker.simulation.specimens import LinearBeamColumn

    stiffness = LinearBeamColumn().elastic_stiffness().tolist()
    worker = {"hardware": {"kind": "simulated", "specimen": {"kind": "linear-beam-column", "params": {},
                                                             "attached": True}},
              "mixed_mode": {"initial_stiffness": stiffness}, "heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S}
    return {"name": "two columns", "boxes": [{"id": "A", "worker": worker},
                                             {"id": "B", "worker": {**worker, "hardware": {
                                                 **worker["hardware"], "seed": 1}},
                                              "placement": {"position_m": [2.0, 0.0, 0.0]}}]}


class Served:
    """The served station: its REST client (the admin holding control), text and binary ports."""

    def __init__(self, base: str, text_port: int, binary_port: int):
        self.text_port, self.binary_port = text_port, binary_port
        self.client = httpx.Client(base_url=base, timeout=60)
        token = self.client.post("/api/auth/login", json={"username": "admin", "password": PASSWORD}).json()["token"]
        self.client.headers["Authorization"] = f"Bearer {token}"

    def command(self, box: str, method: str, **params) -> dict:
        response = self.client.post(f"/api/boxes/{box}/commands/{method}", json=params)
        assert response.status_code == 200, response.text
        return response.json()["result"]

    def pose(self, box: str) -> np.ndarray:
        return np.array(self.command(box, "status")["measured_pose"])

    def text(self) -> LineClient:
        return LineClient(socket.create_connection(("127.0.0.1", self.text_port), timeout=60))


@contextlib.contextmanager
def _served(folder: Path) -> Iterator[Served]:
    data = folder / "data"
    data.mkdir(parents=True)
    (folder / "station.json").write_text(json.dumps(_station_document()))
    (folder / "map.json").write_text(json.dumps({"element_dofs": 2, "transform": {"x": [-1, 1]}, "box": "B"}))
    port, text_port, binary_port = _free_port(), _free_port(), _free_port()
    env = dict(os.environ, LBCB_OM_ADMIN_PASSWORD=PASSWORD,
               LBCB_OM_LOW_DISK_FREE_BYTES="0", LBCB_OM_LOW_DISK_FREE_FRACTION="0")
    with open(folder / "serve.log", "ab") as log:
        serve = subprocess.Popen(
            [sys.executable, "-m", "backend.cli", "serve", "--data-dir", str(data), "--port", str(port),
             "--clock", "virtual", "--remote-control", "--station", str(folder / "station.json"),
             "--gateway-port", str(text_port), "--openfresco-port", str(binary_port),
             "--openfresco-map", str(folder / "map.json")],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        base = f"http://127.0.0.1:{port}"

        def healthy() -> bool:
            health = httpx.get(f"{base}/api/health", timeout=5).json()
            return (health["status"] == "ok" and health["gateway"]["state"] == "running"
                    and all(box["connected"] for box in health["boxes"].values()))

        _wait(healthy, 180, "serve, both workers and the gateway running")
        served = Served(base, text_port, binary_port)
        assert served.client.post("/api/control/claim").status_code == 200
        for box in ("A", "B"):
            served.command(box, "auto_balance")
        for box in ("A", "B"):
            _wait(lambda: served.command(box, "status")["balanced"], 120, f"box {box} balanced")
            served.command(box, "pressure", state="low")
            served.command(box, "pressure", state="high")
        _wait(lambda: socket.create_connection(("127.0.0.1", text_port), timeout=1).close() is None, 60,
              "the text port open")
        yield served
    finally:
        os.killpg(serve.pid, signal.SIGTERM)
        try:
            serve.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(serve.pid, signal.SIGKILL)


@pytest.fixture(scope="module")
def station(tmp_path_factory):
    with _served(tmp_path_factory.mktemp("station-gateway")) as served:
        yield served


def _point(client: LineClient, address: str) -> np.ndarray:
    reply = client.ask(f"get-control-point\tcp\t{address}")
    assert reply[:4] == ["OK", "0", "cp", address], reply
    return np.array([float(v) for v in reply[4:][2::3]])


def _propose(client: LineClient, transaction: str, blocks: dict[str, np.ndarray]) -> list[str]:
    tokens = ["propose", transaction]
    for address, pose in blocks.items():
        tokens.append(address)
        for axis, value in zip("xyz", pose[:3]):
            tokens += [axis, "displacement", f"{value:.10e}"]
    return client.ask("\t".join(tokens))


def test_one_text_proposal_moves_both_boxes_each_to_its_own_target(station):
    client = station.text()
    assert client.ask("open-session\tstation")[0] == "OK"
    try:
        start_a, start_b = _point(client, "MDL-00-01:LBCB1")[:6], _point(client, "MDL-00-01:LBCB2")[:6]
        target_a, target_b = start_a + [MOVE_M, 0, 0, 0, 0, 0], start_b + [0, -MOVE_M, 0, 0, 0, 0]
        reply = _propose(client, "both", {"MDL-00-01:LBCB1": target_a, "MDL-00-01:LBCB2": target_b})
        assert reply[:5] == ["OK", "0", "both", "propose", "Accepted"], reply
        assert client.ask("execute\tboth")[:5] == ["OK", "0", "both", "execute", "Done"]
        np.testing.assert_allclose(_point(client, "MDL-00-01:LBCB1")[:3], target_a[:3], atol=TOLERANCE_M)
        np.testing.assert_allclose(_point(client, "MDL-00-01:LBCB2")[:3], target_b[:3], atol=TOLERANCE_M)
        np.testing.assert_allclose(station.pose("B")[:3], target_b[:3], atol=TOLERANCE_M)   # the box's own account
        reply = _propose(client, "third", {"MDL-00-01:LBCB3": target_a})
        assert reply[0] == "NOK" and "a box this station does not have" in reply[3]
        reply = _propose(client, "back", {"MDL-00-01:LBCB1": start_a, "MDL-00-01:LBCB2": start_b})
        assert reply[0] == "OK" and client.ask("execute\tback")[0] == "OK"
    finally:
        assert client.ask("close-session\tstation")[0] == "OK"


def test_a_binary_session_steps_the_box_of_its_mapping_alone(station):
    before_a, before_b = station.pose("A"), station.pose("B")
    client = BinaryClient(station.binary_port, timeout_s=120)
    client.send(binary_protocol.SET_TRIAL_RESPONSE, 0.0, MOVE_M, 0, 0, 0, 0, 0.01)
    force = client.ask(binary_protocol.GET_FORCE)
    assert force[1] > 0 and np.isfinite(force[:2]).all()
    moved_b, moved_a = station.pose("B") - before_b, station.pose("A") - before_a
    client.send(binary_protocol.SET_TRIAL_RESPONSE, 0.0, 0.0, 0, 0, 0, 0, 0.02)
    client.send(binary_protocol.COMMIT_STATE)
    client.ask(binary_protocol.GET_DISP)
    client.send(binary_protocol.DIE)
    assert client.closed_by_server()
    assert moved_b[0] == pytest.approx(MOVE_M, abs=TOLERANCE_M)
    assert np.abs(moved_a[:3]).max() < TOLERANCE_M


def test_one_remote_session_holds_the_whole_station(station):
    first = station.text()
    assert first.ask("open-session\tfirst")[0] == "OK"
    try:
        second = station.text()
        reply = second.ask("open-session\tsecond")
        assert reply[0] == "NOK" and "holds control" in reply[3]
        binary = BinaryClient(station.binary_port, timeout_s=120)
        assert np.isnan(binary.ask(binary_protocol.GET_FORCE)).all()             # refused: NaN, nothing moves
        binary.send(binary_protocol.DIE)
    finally:
        assert first.ask("close-session\tfirst")[0] == "OK"
