"""What a step's answer saves the protocols: the text get-control-point that follows an
execute answers with that step's end measurement, and the binary getTangentStiff after a
step with the Jacobian the step ended with; neither asks the box again (one call to the
backend less a step). Any other get-control-point reads the box."""

from __future__ import annotations

import dataclasses
import struct

import numpy as np
from binary_client import GENERIC_CLIENT_HEADER
from fakes import FakeRemoteBox

from backend.gateway.binary_protocol import BinarySession, parse_header
from backend.gateway.mapping import default_mapping
from backend.gateway.text_protocol import TextSession


class _CountingBox(FakeRemoteBox):
    """Counts the reads; a step's result carries twice the spring's K (so its use shows)."""

    def __init__(self):
        super().__init__()
        self.reads = {"measured": 0, "stiffness": 0}

    def measured(self):
        self.reads["measured"] += 1
        return super().measured()

    def stiffness(self):
        self.reads["stiffness"] += 1
        return super().stiffness()

    def step(self, target, modes):
        return dataclasses.replace(super().step(target, modes), stiffness=(2 * self.k).tolist())


def _values(reply: str) -> list[float]:
    return [float(v) for v in reply.split("\t")[6::3]]


def test_the_get_control_point_after_an_execute_is_that_steps_end():
    box = _CountingBox()
    session = TextSession(box, "127.0.0.1:5000")
    assert session.handle("open-session\ts").startswith("OK")
    assert session.handle("propose\t1\tMDL-00-01\tx\tdisplacement\t1.0e-03").startswith("OK")
    assert session.handle("execute\t1").endswith("Done")
    reads = box.reads["measured"]
    after_step = session.handle("get-control-point\tcp\tMDL-00-01")
    assert box.reads["measured"] == reads                   # not asked: the step's own measurement
    assert _values(after_step)[0] == 1.0e-03
    box.pose[0] = 0.5e-03                                    # the box moved since (a drift, a hold)
    later = session.handle("get-control-point\tcp\tMDL-00-01")
    assert box.reads["measured"] == reads + 1 and _values(later)[0] == 0.5e-03


def test_a_refused_execute_leaves_no_step_end_to_answer_with():
    box = _CountingBox()
    session = TextSession(box, "127.0.0.1:5000")
    session.handle("open-session\ts")
    session.handle("propose\t1\tMDL-00-01\tx\tdisplacement\t1.0e-03")
    session.handle("execute\t1")
    box.estop()
    session.handle("propose\t2\tMDL-00-01\tx\tdisplacement\t2.0e-03")
    assert session.handle("execute\t2").startswith("NOK")
    reads = box.reads["measured"]
    session.handle("get-control-point\tcp\tMDL-00-01")
    assert box.reads["measured"] == reads + 1


def test_the_tangent_stiffness_after_a_step_is_the_one_it_ended_with():
    box = _CountingBox()
    box.open("127.0.0.1:5000", "s")
    header = parse_header(struct.pack("<11i", *GENERIC_CLIENT_HEADER), 2)
    session = BinarySession(header, default_mapping(), box)
    reads = box.reads["stiffness"]
    message = np.zeros(header.data_size)

    def send(action: int, *values: float):
        message[:] = 0.0
        message[0] = action
        message[1:1 + len(values)] = values
        reply = session.handle(message.tobytes())
        return None if reply is None else np.frombuffer(reply, dtype="<f8")

    send(3, 0.0, 0.002)
    before = send(13)[:4]
    send(14), send(10), send(14)                             # getForce runs the step
    after = send(13)[:4]
    assert box.reads["stiffness"] == reads                   # never asked: the step's answer had it
    np.testing.assert_allclose(after, 2 * before)
