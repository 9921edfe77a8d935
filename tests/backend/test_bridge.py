"""The bridge against a fake worker on a Unix socket: steps stored in sequence
order, acknowledgements that never cover a step not yet stored, and a broken
link reported as "worker unavailable"."""

from __future__ import annotations

import json
import socket
import threading

import pytest

from api_fixtures import wait_until
from backend.runtime.bridge import MAX_PARAMS_BYTES, StepSequence, WorkerBridge, WorkerUnavailable
from control_worker.worker.client import WorkerClient, WorkerError


class FakeWorker:
    """Answers ``status`` (journal acked at ``acked_seq``), ``heartbeat`` and ``ack``
    on one connection; pushes ``first_events`` right after the connection opens."""

    def __init__(self, path: str, acked_seq: int, first_events: list[dict]):
        self.acked_seq, self.first_events = acked_seq, first_events
        self.acks: list[int] = []
        self.requests: list[str] = []
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.server.bind(path)
        self.server.listen(1)
        self.connection: socket.socket | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _send(self, message: dict) -> None:
        self.connection.sendall((json.dumps(message) + "\n").encode())

    def _serve(self) -> None:
        self.connection, _ = self.server.accept()
        for event in self.first_events:           # e.g. a live step ahead of a redelivered one
            self._send(event)
        buffer = b""
        while chunk := self.connection.recv(65536):
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                request = json.loads(line)
                self.requests.append(request["method"])
                result: dict = {}
                if request["method"] == "status":
                    result = {"journal": {"acked_seq": self.acked_seq}}
                elif request["method"] == "ack":
                    self.acks.append(request["params"]["up_to"])
                    self.acked_seq = request["params"]["up_to"]
                self._send({"id": request["id"], "result": result})

    def push(self, event: dict) -> None:
        self._send(event)

    def close(self) -> None:
        if self.connection is not None:
            self.connection.close()
        self.server.close()


def _step(seq: int, redelivered: bool = False) -> dict:
    return {"event": "step", "data": {"seq": seq, "record": {"n": seq}, "redelivered": redelivered}}


@pytest.fixture
def socket_path(tmp_path):
    return str(tmp_path / "worker.sock")


def test_a_live_step_ahead_of_a_redelivered_one_is_stored_after_it(socket_path):
    # after a reconnect: steps 1-2 acknowledged, 3 redelivered, but the live 4 came first
    worker = FakeWorker(socket_path, acked_seq=2, first_events=[_step(4), _step(3, True)])
    stored: list[int] = []
    acks_when_stored: list[list[int]] = []

    def store(entry):
        acks_when_stored.append(list(worker.acks))
        stored.append(entry["seq"])

    bridge = WorkerBridge(socket_path, store, heartbeat_period_s=0.2)
    bridge.start()
    try:
        wait_until(lambda: worker.acks and worker.acks[-1] == 4, 10.0, message="the ack of 4")
        assert stored == [3, 4]
        assert all(ack < 3 for ack in acks_when_stored[0])          # nothing acked before 3 was stored
        assert worker.acks == [4]                                   # one cumulative ack, once both are stored
        worker.push(_step(3, True))                                 # a duplicate: dropped, not acked again
        worker.push(_step(5))
        wait_until(lambda: worker.acks[-1] == 5, 10.0, message="the ack of 5")
        assert stored == [3, 4, 5] and worker.acks == [4, 5]
    finally:
        bridge.stop()
        worker.close()


def test_a_gap_holds_back_later_steps_and_their_ack():
    sequence = StepSequence(acked_seq=10)
    assert sequence.receive({"seq": 12}) == [] and sequence.held == 1
    assert sequence.receive({"seq": 13}) == []
    assert sequence.stored_up_to == 10                              # nothing to acknowledge yet
    ready = sequence.receive({"seq": 11})
    assert [e["seq"] for e in ready] == [11, 12, 13]
    for entry in ready:
        sequence.stored(entry)
    assert sequence.stored_up_to == 13 and sequence.held == 0
    assert sequence.receive({"seq": 9}) == [] and sequence.held == 0   # already stored


def test_a_broken_link_is_worker_unavailable(socket_path):
    worker = FakeWorker(socket_path, acked_seq=0, first_events=[])
    bridge = WorkerBridge(socket_path, lambda entry: None)      # not started: the client is ours
    bridge.client = WorkerClient(socket_path, connect_timeout_s=5.0)
    try:
        bridge.client.sock.shutdown(socket.SHUT_WR)             # a broken pipe under the next send
        assert bridge.client.connected
        with pytest.raises(WorkerUnavailable):
            bridge.call("status", timeout_s=2.0)
    finally:
        bridge.client.close()
        worker.close()


def test_oversized_or_non_finite_parameters_never_reach_the_worker(socket_path):
    worker = FakeWorker(socket_path, acked_seq=0, first_events=[])
    bridge = WorkerBridge(socket_path, lambda entry: None, heartbeat_period_s=0.2)
    bridge.start()
    try:
        wait_until(lambda: bridge.connected and "heartbeat" in worker.requests, 10.0, message="the connection")
        for params in ({"pad": "x" * (MAX_PARAMS_BYTES + 1)}, {"delta_m": float("nan")},
                       {"delta_m": float("inf")}):
            with pytest.raises(WorkerError) as refused:
                bridge.call("jog", params, timeout_s=2.0)
            assert refused.value.code == "invalid-params"
        assert "jog" not in worker.requests
        assert bridge.call("status", timeout_s=2.0) == {"journal": {"acked_seq": 0}}
    finally:
        bridge.stop()
        worker.close()
