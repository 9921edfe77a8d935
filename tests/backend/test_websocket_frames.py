"""Frames that are no request on the websockets: answered, never a traceback.

A binary frame, text that is not JSON, and JSON nested deeper than a REST body
may be (60 KB of ``[`` made ``json.loads`` raise RecursionError) get a JSON-RPC
parse error on ``/ws/commands``, whose socket then goes on answering; as the
first message of ``/ws/telemetry`` they get an error and the close (1003).
A backend without a worker is enough: none of this reaches it.
"""

from __future__ import annotations

import logging

import pytest
from starlette.websockets import WebSocketDisconnect

from backend_app_fixtures import ADMIN_PASSWORD, app_without_worker

PARSE_ERROR, INVALID_REQUEST = -32700, -32600
BAD_FRAMES = [
    ("bytes", b'{"jsonrpc": "2.0", "id": 1, "method": "status"}', "binary frame"),
    ("text", "[" * 60_000, "nested deeper than"),
    ("text", '{"a": ' * 9_000 + "1" + "}" * 9_000, "nested deeper than"),          # 63 KB
    ("text", '{"jsonrpc": "2.0", "id": 1, "method": "status", "params": {"x": ' + "[" * 40 + "]" * 40 + "}}",
     "nested deeper than"),
    ("text", "{not json", "not JSON"),
]


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    with app_without_worker(tmp_path_factory.mktemp("ws-frames") / "data") as client:
        login = client.post("/api/auth/login", json={"username": "admin", "password": ADMIN_PASSWORD})
        client.token = login.json()["token"]
        yield client


def _send(ws, kind: str, frame) -> None:
    ws.send_bytes(frame) if kind == "bytes" else ws.send_text(frame)


def _no_traceback(caplog) -> None:
    logged = [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert not logged, [r.getMessage() for r in logged]


def test_a_bad_frame_on_the_commands_socket_gets_a_parse_error_and_the_socket_lives_on(client, caplog):
    caplog.set_level(logging.INFO)
    with client.websocket_connect(f"/ws/commands?token={client.token}") as ws:
        for kind, frame, mentions in BAD_FRAMES:
            _send(ws, kind, frame)
            reply = ws.receive_json()
            assert reply["id"] is None and reply["error"]["code"] == PARSE_ERROR, (kind, reply)
            assert mentions in reply["error"]["message"], reply
        ws.send_text('{"jsonrpc": "2.0", "id": 7, "method": 3}')                  # answered as before
        assert ws.receive_json()["error"]["code"] == INVALID_REQUEST
        ws.send_text('{"jsonrpc": "2.0", "id": 8, "method": "status", "params": {"x": ' + "[" * 14 + "]" * 14
                     + "}}")                                                      # as deep as a REST body may be
        assert ws.receive_json()["id"] == 8
    _no_traceback(caplog)


@pytest.mark.parametrize("kind, frame, mentions", BAD_FRAMES[:3])
def test_a_bad_first_message_on_the_telemetry_socket_gets_an_error_and_the_close(client, caplog, kind, frame,
                                                                                 mentions):
    caplog.set_level(logging.INFO)
    with client.websocket_connect(f"/ws/telemetry?token={client.token}") as ws:
        _send(ws, kind, frame)
        reply = ws.receive_json()
        assert reply["type"] == "error" and mentions in reply["message"], reply
        with pytest.raises(WebSocketDisconnect) as closed:
            ws.receive_json()
        assert closed.value.code == 1003
    _no_traceback(caplog)
