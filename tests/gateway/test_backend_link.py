"""The gateway's link to the backend (``BackendRemoteBox``): one kept-alive HTTP
connection per calling thread, never reused after it lay idle long enough for the
server to be closing it, and every failure a refusal (nothing is sent twice)."""

from __future__ import annotations

import json
import socket
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from backend.gateway import remote_box
from backend.gateway.remote_box import BackendRemoteBox, RemoteRefused


class _Backend(ThreadingHTTPServer):
    """Answers every internal route with its name; counts connections and requests."""

    daemon_threads = True

    def __init__(self):
        self.connections = 0
        self.requests: list[tuple[str, dict]] = []
        self.status = 200
        self.hang_up = False
        super().__init__(("127.0.0.1", 0), _Handler)

    def get_request(self):
        self.connections += 1
        return super().get_request()


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])) or b"{}")
        self.server.requests.append((self.path, body))
        if self.server.hang_up:
            self.close_connection = True
            return
        assert self.headers["X-Gateway-Token"] == "t0ken"
        answer = json.dumps({"measured": [0.0] * 6, "loads": [0.0] * 6, "detail": "refused here"}).encode()
        self.send_response(self.server.status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(answer)))
        self.end_headers()
        self.wfile.write(answer)

    def log_message(self, *args):
        pass


@pytest.fixture()
def backend():
    server = _Backend()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def _box(server) -> BackendRemoteBox:
    return BackendRemoteBox(f"http://127.0.0.1:{server.server_address[1]}", "t0ken")


def test_calls_from_one_thread_share_one_connection(backend):
    box = _box(backend)
    for _ in range(5):
        box.measured()
    assert len(backend.requests) == 5 and backend.connections == 1


def test_each_thread_has_its_own_connection(backend):
    box = _box(backend)
    box.measured()
    other = threading.Thread(target=box.measured)
    other.start()
    other.join()
    assert backend.connections == 2


def test_a_connection_idle_too_long_is_replaced_before_the_request(backend, monkeypatch):
    box = _box(backend)
    box.measured()
    monkeypatch.setattr(remote_box, "IDLE_REUSE_S", 0.0)
    box.check([0.0] * 6, ["displacement"] * 6)
    assert backend.connections == 2 and len(backend.requests) == 2          # sent once, on the new one


def test_a_refusal_carries_the_backends_reason_and_the_link_stays_usable(backend):
    box = _box(backend)
    backend.status = 409
    with pytest.raises(RemoteRefused, match="refused here"):
        box.step([0.0] * 6, ["displacement"] * 6)
    backend.status = 200
    assert box.measured() == ([0.0] * 6, [0.0] * 6)
    assert backend.connections == 1


def test_a_connection_dropped_without_an_answer_is_a_refusal_and_the_next_call_reconnects(backend):
    box = _box(backend)
    box.measured()
    backend.hang_up = True
    with pytest.raises(RemoteRefused, match="did not answer"):
        box.step([0.0] * 6, ["displacement"] * 6)
    backend.hang_up = False
    assert box.measured() == ([0.0] * 6, [0.0] * 6)
    assert backend.connections == 2
    assert [path for path, _ in backend.requests].count("/api/gateway/internal/step") == 1   # never resent


def test_a_backend_that_is_not_there_is_a_refusal():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(RemoteRefused, match="did not answer"):
        BackendRemoteBox(f"http://127.0.0.1:{port}", "t0ken").measured()


def test_a_backend_url_that_is_not_http_is_refused_at_once():
    with pytest.raises(ValueError, match=r"http\(s\)://host:port"):
        BackendRemoteBox("ftp://127.0.0.1:1", "t0ken")
