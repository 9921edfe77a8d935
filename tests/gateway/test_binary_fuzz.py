"""Seeded, bounded fuzz of the binary server: garbage, truncated messages, wrong
size headers, NaN and unknown actions, actions out of order. The server stays
up, closes that connection or answers it as refused (NaN, closed on DIE), the box
never moves, and no thread or session is left behind."""

from __future__ import annotations

import math
import random
import struct
import threading

import numpy as np
import pytest
from binary_client import GENERIC_CLIENT_HEADER, BinaryClient, wait_until
from fakes import FakeRemoteBox

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping

CASES = 120
BAD_ACTIONS = (math.nan, math.inf, -math.inf, -1.0, 0.0, 1.0, 2.0, 3.5, 16.0, 98.0, 100.0, 1e300)
REPLYING = (6, 7, 8, 9, 10, 11, 12, 13, 14, 15)


def _garbage_header(rng, port):
    client = BinaryClient(port, header=None)
    client.sock.sendall(rng.randbytes(rng.randrange(0, 100)))
    return client, False


def _wrong_sizes(rng, port):
    header = [rng.choice((-5, -1, 0, 1, 2, 3, 7, 255, 10**6, 2**31 - 1)) for _ in range(11)]
    return BinaryClient(port, header=header), False


def _garbage_message(rng, port):
    client = BinaryClient(port)
    client.sock.sendall(rng.randbytes(rng.randrange(1, 3 * 2048)))
    return client, False


def _bad_action(rng, port):
    client = BinaryClient(port)
    client.send(rng.choice(BAD_ACTIONS), *(rng.uniform(-1, 1) for _ in range(7)))
    return client, True


def _non_finite_trial(rng, port):
    client = BinaryClient(port)
    values = [0.0, rng.uniform(-0.001, 0.001), 0, 0, 0, 0, rng.uniform(0, 1)]
    values[rng.randrange(len(values))] = rng.choice((math.nan, math.inf, -math.inf))
    client.send(3, *values)
    client.send(rng.choice((4, 5, 6, 7, 10)))
    return client, True


def _truncated(rng, port):
    client = BinaryClient(port)
    client.sock.sendall(b"\0" * rng.randrange(1, 2048))
    return client, False


def _out_of_order(rng, port):
    client = BinaryClient(port)
    for _ in range(rng.randrange(1, 8)):
        action = rng.choice((4, 5) + REPLYING)
        if action in REPLYING:
            assert np.all(np.isfinite(client.ask(action)))
        else:
            client.send(action)
    return client, False


KINDS = (_garbage_header, _wrong_sizes, _garbage_message, _bad_action, _non_finite_trial, _truncated, _out_of_order)


@pytest.mark.parametrize("seed", [12, 2026])
def test_fuzzed_clients_never_move_the_box_and_the_server_stays_up(seed):
    rng = random.Random(seed)
    box = FakeRemoteBox()
    server = BinaryServer(box, default_mapping(), port=0, policy=AccessPolicy(idle_timeout_s=5.0))
    server.start()
    threads_before = threading.active_count()
    try:
        for case in range(CASES):
            kind = rng.choice(KINDS)
            client, server_must_refuse = kind(rng, server.port)
            if server_must_refuse:
                assert client.refused(), f"case {case} ({kind.__name__}) not refused"
            client.close()
            assert wait_until(lambda: server.accepted == case + 1 and not server.sessions()), \
                f"case {case} ({kind.__name__}) not ended"
            assert box.steps == [], f"case {case} ({kind.__name__}) moved the box"
        assert wait_until(lambda: threading.active_count() <= threads_before)
        good = BinaryClient(server.port)
        good.send(3, 0.0, 0.001)
        assert good.ask(10)[1] == pytest.approx(1.0e6 * 0.001)
        good.close()
        assert len(box.steps) == 1
    finally:
        server.stop()


def test_a_size_header_claiming_a_huge_message_is_refused_before_any_buffer_is_made():
    box = FakeRemoteBox()
    server = BinaryServer(box, default_mapping(), port=0)
    server.start()
    try:
        client = BinaryClient(server.port, header=None)
        client.sock.sendall(struct.pack("<11i", *GENERIC_CLIENT_HEADER[:-1], 2**31 - 1))
        assert client.closed_by_server()
        assert box.session is None
    finally:
        server.stop()
