"""The worker's command channel's sending side (``control_worker.worker.channel.Client.send``):
a message leaves on the sending thread when nothing is queued before it, keeps its order
behind queued ones when the socket is full, and a client that stops reading is dropped,
never waited for. A real Unix socket; no worker."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest

from control_worker.worker import channel as channel_module
from control_worker.worker.channel import CommandChannel


@pytest.fixture()
def channel(tmp_path):
    made = CommandChannel(str(tmp_path / "channel.sock"), immediate={})
    yield made
    made.close(flush_s=0.5)


def _connect(channel: CommandChannel) -> tuple[socket.socket, channel_module.Client]:
    peer = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    peer.connect(channel.path)
    deadline = time.monotonic() + 10
    while not channel._clients:
        assert time.monotonic() < deadline, "the channel never accepted the connection"
        time.sleep(0.005)
    [client] = list(channel._clients)
    return peer, client


def _read_lines(peer: socket.socket, count: int) -> list[dict]:
    peer.settimeout(10)
    buffer, lines = b"", []
    while len(lines) < count:
        chunk = peer.recv(1 << 20)
        assert chunk, f"the channel hung up after {len(lines)} of {count} messages"
        buffer += chunk
        *complete, buffer = buffer.split(b"\n")
        lines += [json.loads(line) for line in complete]
    return lines


def test_a_message_leaves_on_the_sending_thread_when_nothing_is_queued(channel):
    peer, client = _connect(channel)
    queued = []
    put = client.outbox.put_nowait
    client.outbox.put_nowait = lambda data: (queued.append(data), put(data))
    for k in range(5):
        client.send({"id": k, "result": "ok"})
    assert [m["id"] for m in _read_lines(peer, 5)] == [0, 1, 2, 3, 4]
    assert queued == []                         # no hand-off to the writing thread
    peer.close()


def test_messages_keep_their_order_behind_queued_ones_from_every_thread(channel):
    """Senders on four threads fill a small socket buffer while a reader empties it: what the kernel
    does not take goes to the writer, and nothing sent after it overtakes it (a direct send
    into the room the reader made would). Once the backlog is out, messages leave directly
    again."""
    peer, client = _connect(channel)
    client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)     # fills after a message or two
    padding = "x" * 5_000
    peer.settimeout(10)
    received = bytearray()
    queued = []
    put = client.outbox.put_nowait
    client.outbox.put_nowait = lambda data: (queued.append(data), put(data))

    def slow_reader() -> None:
        while len(received.split(b"\n")) <= 240:
            chunk = peer.recv(4096)
            assert chunk
            received.extend(chunk)

    def sender(thread: int) -> None:
        for k in range(60):
            client.send({"thread": thread, "k": k, "padding": padding})

    reading = threading.Thread(target=slow_reader)
    reading.start()
    senders = [threading.Thread(target=sender, args=(t,)) for t in range(4)]
    for thread in senders:
        thread.start()
    for thread in senders:
        thread.join(30)
    reading.join(30)
    assert not reading.is_alive(), "not every message arrived"
    assert queued                               # the socket filled: some went through the writer
    messages = [json.loads(line) for line in bytes(received).split(b"\n")[:240]]
    for thread in range(4):
        assert [m["k"] for m in messages if m["thread"] == thread] == list(range(60))

    # the reader can have the last bytes before the writer counts them written
    deadline = time.monotonic() + 10
    while client._queued and time.monotonic() < deadline:
        time.sleep(0.01)
    queued.clear()
    client.send({"id": "after", "result": "ok"})
    assert _read_lines(peer, 1) == [{"id": "after", "result": "ok"}] and queued == []
    peer.close()


def test_a_client_that_stops_reading_is_dropped_and_the_sender_never_waits(channel, monkeypatch):
    monkeypatch.setattr(channel_module, "OUTBOX", 20)
    silent, client = _connect(channel)
    sent = []

    def flood() -> None:
        for k in range(200):
            client.send({"id": k, "padding": "y" * 65_536})
            sent.append(k)

    flooding = threading.Thread(target=flood)
    flooding.start()
    flooding.join(30)
    assert not flooding.is_alive(), "a send waited for a client that does not read"
    assert len(sent) == 200 and not client.alive and channel.clients == 0
    # the channel serves the next client as before
    peer, other = _connect(channel)
    other.send({"id": "next", "result": "ok"})
    assert _read_lines(peer, 1) == [{"id": "next", "result": "ok"}]
    silent.close()
    peer.close()


def test_a_send_to_a_client_that_went_away_drops_it_quietly(channel):
    peer, client = _connect(channel)
    peer.close()
    for k in range(50):                         # the first sends may still fit; none raises
        client.send({"id": k, "result": "ok"})
    deadline = time.monotonic() + 10
    while client.alive or channel.clients:
        assert time.monotonic() < deadline, "a client that went away was kept"
        time.sleep(0.01)
