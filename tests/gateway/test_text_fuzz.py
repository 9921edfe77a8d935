"""Seeded, bounded fuzzing of the text gateway: truncated, oversized and garbage
messages, NaN, commands out of order, a client that stops reading. The gateway stays
up, answers NOK or closes that connection, moves the box only for an execute of a
proposal it accepted, and keeps its memory bounded."""

from __future__ import annotations

import random
import socket
import time
import tracemalloc

import pytest

from backend.gateway.access import AccessPolicy
from fakes import FakeRemoteBox, RunningTextServer

VALID = [
    "open-session\ts1",
    "set-parameter\tp\tnstep\t3",
    "get-parameter\tg\tMDL-00-01\tnstep",
    "propose\tt{n}\tMDL-00-01\tx\tdisplacement\t1.0000000000e-03\tz\tforce\t2.0000000000e+03",
    "propose\tt{n}\tMDL-00-01\ty\trotation\t1.0e-3\tMDL-00-01:LBCB1\tx\tmoment\t5.0e+00",
    "execute\tt{n}",
    "cancel\tt{n}",
    "get-control-point\tc\tMDL-00-01",
    "close-session\tend",
]
TOKENS = ["nan", "NaN", "inf", "-inf", "1e999", "", "MDL-00-09", "LBCB1", "w", "velocity", "\x00", "é",
          "1.0e-3", "propose", "execute", "MDL-00-01", "x", "displacement", "force", "9" * 200]


def mutate(rng: random.Random, n: int) -> bytes:
    """One fuzzed message (with or without its end of line)."""
    line = rng.choice(VALID).format(n=rng.randrange(4))
    kind = rng.randrange(6)
    if kind == 0:                                   # truncated anywhere
        line = line[:rng.randrange(len(line) + 1)]
    elif kind == 1:                                 # a token replaced
        tokens = line.split("\t")
        tokens[rng.randrange(len(tokens))] = rng.choice(TOKENS)
        line = "\t".join(tokens)
    elif kind == 2:                                 # tokens inserted or dropped
        tokens = line.split("\t")
        if rng.random() < 0.5 and len(tokens) > 1:
            del tokens[rng.randrange(len(tokens))]
        else:
            tokens.insert(rng.randrange(len(tokens) + 1), rng.choice(TOKENS))
        line = "\t".join(tokens)
    elif kind == 3:                                 # binary garbage
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))).replace(b"\n", b"") + b"\n"
    data = line.encode("utf-8", errors="replace")
    return data + rng.choice([b"\r\n", b"\n", b"\r\n"])


def steps_match_accepted_executes(log: list[tuple[str, str]], box: FakeRemoteBox) -> None:
    """Every step the box took is an execute answered Done of a proposal answered Accepted."""
    done = [reply for _, reply in log if reply.startswith("OK\t0\t") and reply.endswith("\texecute\tDone")]
    assert len(done) == len(box.steps)
    accepted = {reply.split("\t")[2] for _, reply in log if reply.endswith("\tpropose\tAccepted")}
    assert {reply.split("\t")[2] for reply in done} <= accepted
    for target, modes in box.steps:
        for value, mode, pose_band, load_band in zip(target, modes, box.pose_limits, box.load_limits):
            assert abs(value) <= (load_band if mode == "load" else pose_band)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fuzzed_messages_get_nok_or_close_and_the_box_moves_only_when_accepted(seed):
    rng = random.Random(seed)
    box = FakeRemoteBox()
    log: list[tuple[str, str]] = []
    with RunningTextServer(box, AccessPolicy(max_message_bytes=1024)) as gateway:
        client = gateway.connect()
        for n in range(300):
            message = mutate(rng, n)
            if rng.random() < 0.02:                 # now and then an oversized line
                message = b"propose\tbig\t" + b"x" * 4000 + b"\n"
            try:
                client.sock.sendall(message)
                reply = client.read_line() if message.endswith(b"\n") else None
            except OSError:
                reply = None
            if reply is None:                       # closed (oversized, close-session) or no end of line
                client.close()
                client = gateway.connect()
                continue
            assert reply.startswith(("OK\t0\t", "NOK\t0\t")), reply
            log.append((message.decode("utf-8", errors="replace"), reply))
        client.close()
        assert gateway.connect().ask("open-session\tstill-up")[0] in ("OK", "NOK")
    steps_match_accepted_executes(log, box)
    assert sum(reply.startswith("NOK") for _, reply in log) > 100


def test_an_oversized_message_is_nok_and_closes_only_that_connection():
    box = FakeRemoteBox()
    with RunningTextServer(box, AccessPolicy(max_message_bytes=1024)) as gateway:
        other = gateway.connect()
        other.ask("open-session\tother")
        client = gateway.connect()
        client.sock.sendall(b"propose\tbig\tMDL-00-01" + b"\tx\tdisplacement\t1.0e-3" * 100 + b"\n")
        reply = client.read_line()
        assert reply.startswith("NOK") and "longer than 1024" in reply
        assert client.read_line() is None
        assert other.ask("get-control-point\tc\tMDL-00-01")[0] == "OK"
    assert box.steps == []


def test_a_truncated_execute_never_runs():
    box = FakeRemoteBox()
    with RunningTextServer(box) as gateway:
        client = gateway.connect()
        client.ask("open-session\ts")
        client.ask("propose\tt1\tMDL-00-01\tx\tdisplacement\t1.0e-3")
        client.sock.sendall(b"execute\tt1")        # no end of line, then gone
        client.close()
        deadline = time.monotonic() + 10
        while box.session is not None and time.monotonic() < deadline:
            time.sleep(0.01)
    assert box.steps == [] and box.session is None


def test_a_client_that_stops_reading_is_dropped_and_memory_stays_bounded():
    box = FakeRemoteBox()
    policy = AccessPolicy(write_timeout_s=0.5)
    tracemalloc.start()
    try:
        with RunningTextServer(box, policy) as gateway:
            client = gateway.connect()
            client.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            client.ask("open-session\ts")
            request = b"get-control-point\tc\tMDL-00-01\n" * 1000
            sent = 0
            client.sock.settimeout(0.2)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:     # keeps sending, never reads
                try:
                    client.sock.sendall(request)
                    sent += len(request)
                except (socket.timeout, OSError):
                    break
            _, peak = tracemalloc.get_traced_memory()
            assert peak < 20 * 2 ** 20
            deadline = time.monotonic() + 10
            while gateway.server.sessions() and time.monotonic() < deadline:
                time.sleep(0.05)
            assert gateway.server.sessions() == []  # dropped
            assert box.session is None and box.holds == ["remote client disconnected"]
            assert gateway.connect().ask("open-session\tnext")[0] == "OK"
    finally:
        tracemalloc.stop()
    assert box.steps == []
