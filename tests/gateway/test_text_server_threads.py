"""The text server's thread per connection at its edges: the idle timeout counts for a
whole line (a client trickling bytes without ever ending one is timed out), and a client
that sends its next line while a step runs is not taken for gone."""

from __future__ import annotations

import threading
import time

from backend.gateway.access import AccessPolicy
from fakes import FakeRemoteBox, RunningTextServer


def test_a_line_trickled_without_its_end_still_meets_the_idle_timeout():
    box = FakeRemoteBox()
    with RunningTextServer(box, AccessPolicy(idle_timeout_s=1.0)) as gateway:
        client = gateway.connect()
        assert client.ask("open-session\ts")[0] == "OK"
        client.sock.settimeout(0.2)
        reply, deadline = None, time.monotonic() + 10.0
        while reply is None and time.monotonic() < deadline:     # a byte every 0.2 s, never a line's end
            try:
                client.sock.sendall(b"g")
                reply = client.read_line()
            except TimeoutError:
                pass
            except OSError:
                break
        assert reply is not None and reply.startswith("NOK") and "idle timeout" in reply
    assert box.holds[0] == "idle timeout" and box.session is None


def test_a_line_sent_while_the_step_runs_is_answered_after_it_and_nothing_holds():
    started, release = threading.Event(), threading.Event()

    class SlowBox(FakeRemoteBox):
        def step(self, target, modes):
            started.set()
            assert release.wait(10)
            return super().step(target, modes)

    box = SlowBox()
    with RunningTextServer(box) as gateway:
        client = gateway.connect()
        assert client.ask("open-session\ts")[0] == "OK"
        client.ask("propose\tp\tMDL-00-01\tx\tdisplacement\t1.0e-3")
        client.send("execute\tp")
        assert started.wait(10)
        client.send("get-control-point\tcp\tMDL-00-01")    # pipelined: the step is still running
        time.sleep(0.2)                                   # several looks for the client having gone
        release.set()
        assert client.read_line().split("\t")[:4] == ["OK", "0", "p", "execute"]
        assert client.read_line().split("\t")[:3] == ["OK", "0", "cp"]
    assert box.holds[:1] == ["remote client disconnected"] and len(box.steps) == 1
