"""The command-channel client under concurrent use: the backend sends from several
threads at once (the bridge's heartbeats, the e-stop thread, request threads), so
every request must reach the worker as one whole line, and a line that is not
JSON from the other end ends the connection cleanly instead of killing the reader.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from control_worker.worker.client import WorkerClient, WorkerError


class EchoWorker:
    """A fake worker: answers every line with its id and the length of its params,
    or records it as torn when it is not one JSON request."""

    def __init__(self, path: str):
        self.server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.server.bind(path)
        self.server.listen(1)
        self.torn: list[bytes] = []
        self.conn: socket.socket | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        self.conn, _ = self.server.accept()
        self.conn.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)   # force partial sends
        buffer = b""
        while chunk := self._receive():
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                try:
                    request = json.loads(line)
                    reply = {"id": request["id"], "result": len(request["params"]["blob"])}
                except (ValueError, KeyError, TypeError):
                    self.torn.append(line[:80])
                    continue
                self.conn.sendall((json.dumps(reply) + "\n").encode())

    def _receive(self) -> bytes:
        try:
            return self.conn.recv(1024)
        except OSError:                  # closed by close() under the read
            return b""

    def close(self) -> None:
        if self.conn is not None:
            self.conn.shutdown(socket.SHUT_RDWR)
            self.thread.join(10.0)
            self.conn.close()
        self.server.close()


def test_requests_from_many_threads_arrive_whole(tmp_path):
    worker = EchoWorker(str(tmp_path / "w.sock"))
    client = WorkerClient(str(tmp_path / "w.sock"), connect_timeout_s=2.0)
    errors: list[BaseException] = []

    def send(k: int) -> None:
        try:
            for n in range(40):
                blob = chr(ord("a") + k) * (20_000 + n)
                assert client.request("status", {"blob": blob}, timeout_s=20.0) == len(blob)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=send, args=(k,)) for k in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60.0)
    client.close()
    worker.close()
    assert not worker.torn, f"{len(worker.torn)} requests arrived interleaved, e.g. {worker.torn[0]!r}"
    assert not errors, errors[0]


def test_a_reply_that_is_not_json_ends_the_connection(tmp_path):
    path = str(tmp_path / "w.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    client = WorkerClient(path, connect_timeout_s=2.0)
    conn, _ = server.accept()
    conn.sendall(b"this is not json\n")
    with pytest.raises(WorkerError, match="disconnected"):
        client.request("status", {}, timeout_s=5.0)
    assert not client.connected
    conn.close()
    server.close()


def test_a_request_racing_the_readers_close_is_told_disconnected(tmp_path):
    """The reader ends the link (a reply that is not JSON) while another thread sends:
    found in CI, the request wrote to the just-closed socket and raised ``OSError``
    (EBADF) instead of ``WorkerError("disconnected")``. The race is made certain here:
    a request is sent from inside the reader's own ``close``."""
    outcomes: list[BaseException] = []

    class Racing(WorkerClient):
        def _read(self) -> None:
            self.reader = threading.current_thread()
            super()._read()

        def close(self) -> None:
            super().close()
            if threading.current_thread() is getattr(self, "reader", None) and not outcomes:
                try:
                    self.request("status", {}, timeout_s=0.5)
                except BaseException as exc:  # noqa: BLE001 - asserted below
                    outcomes.append(exc)

    path = str(tmp_path / "w.sock")
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(path)
    server.listen(1)
    Racing(path, connect_timeout_s=2.0)
    conn, _ = server.accept()
    conn.sendall(b"this is not json\n")
    deadline = time.monotonic() + 10.0
    while not outcomes and time.monotonic() < deadline:
        time.sleep(0.01)
    conn.close()
    server.close()
    assert len(outcomes) == 1
    assert isinstance(outcomes[0], WorkerError) and "disconnected" in str(outcomes[0]), repr(outcomes[0])
