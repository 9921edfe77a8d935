"""What a binary client sees when the gateway refuses its session or ends it.

The protocol has no error message, and OpenSees's ``genericClient`` never notices
a closed connection: its socket read loops on it at full CPU, for ever (seen with
openseespy 3.7). So a refused connection is answered, not closed: every request
that expects a reply gets ``dataSize`` NaN, the box never moves, control is
released for the next session, and DIE closes it. The reason is in gateway.log
and in ``sessions()`` (``/api/health``).
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from binary_client import BinaryClient, wait_until
from fakes import FakeRemoteBox

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import default_mapping
from backend.gateway.remote_box import RemoteRefused

NO_STIFFNESS = "no stiffness: run measure_stiffness or enter mixed_mode.initial_stiffness"


class NoStiffnessBox(FakeRemoteBox):
    """A box that has no stiffness to give (none measured or entered)."""

    def stiffness(self):
        raise RemoteRefused(NO_STIFFNESS)


@pytest.fixture
def no_stiffness_server():
    box = NoStiffnessBox()
    server = BinaryServer(box, default_mapping(), port=0, policy=AccessPolicy())
    server.start()
    yield server
    server.stop()


def test_a_session_refused_for_want_of_a_stiffness_is_answered_nan_and_says_why(no_stiffness_server):
    server, box = no_stiffness_server, no_stiffness_server.box
    client = BinaryClient(server.port)
    mass = client.ask(15)                                      # genericClient's first request
    assert mass.shape == (256,) and np.all(np.isnan(mass))
    assert wait_until(lambda: [s.get("refused") for s in server.sessions()] == [NO_STIFFNESS])
    assert box.session is None and box.closed_sessions == 1   # control released at once
    client.send(3, 0.0, 1e-3)
    assert np.all(np.isnan(client.ask(10)))
    assert box.steps == []
    client.send(99)
    assert client.closed_by_server()
    assert wait_until(lambda: not server.sessions())


def test_a_header_the_mapping_does_not_serve_is_answered_nan_too(no_stiffness_server):
    client = BinaryClient(no_stiffness_server.port, header=(3, 3, 3, 0, 1, 0, 0, 0, 3, 0, 256))
    assert client.refused()
    assert no_stiffness_server.box.session is None


REFUSED_MODEL = """
import sys
import openseespy.opensees as ops
ops.model('basic', '-ndm', 1, '-ndf', 1)
ops.node(1, 0.0)
ops.node(2, 0.0)
ops.fix(1, 1)
ops.mass(2, 100.0)
ops.element('genericClient', 1, '-node', 1, 2, '-dof', 1, '-dof', 1, '-server', int(sys.argv[1]), '127.0.0.1')
ops.timeSeries('Path', 1, '-dt', 0.01, '-values', *[0.1] * 10)
ops.pattern('UniformExcitation', 1, 1, '-accel', 1)
ops.constraints('Plain')
ops.numberer('Plain')
ops.system('FullGeneral')
ops.algorithm('Linear')
ops.integrator('AlphaOS', 0.9)
ops.analysis('Transient')
print(ops.analyze(1, 0.01), ops.nodeDisp(2, 1))
ops.wipe()
"""


def test_opensees_sees_nan_at_once_instead_of_hanging(no_stiffness_server):
    pytest.importorskip("openseespy.opensees", reason="openseespy does not import (pip install openseespy; "
                                                      "Debian needs libblas3)")
    done = subprocess.run([sys.executable, "-c", REFUSED_MODEL, str(no_stiffness_server.port)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[1] == "nan"                     # the displacement: NaN
    assert wait_until(lambda: not no_stiffness_server.sessions())       # wipe sent DIE: closed
    assert no_stiffness_server.box.steps == []
