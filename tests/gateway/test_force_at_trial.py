"""The force a remote coordinator is answered: the measurement, or the force at its
trial (the I-modification, Eq. 2.11, at the control point with the box's Jacobian).

A box that lands within its servo tolerance of the target, not on it: the
``MissingBox`` below overshoots every displacement target by 15 µm (the 20 µm
tolerance of the real box allows that). On a linear spring the force at the
trial is exactly K·trial, so the corrected answers are exact here.
"""

from __future__ import annotations

import numpy as np
import pytest
from binary_client import BinaryClient
from fakes import DEFAULT_STIFFNESS, FakeRemoteBox

from backend.gateway.access import AccessPolicy
from backend.gateway.binary_server import BinaryServer
from backend.gateway.mapping import (Mapping, MappingError, at_target, condensed_stiffness, default_mapping,
                                     mapping_from_dict)
from backend.gateway.text_protocol import TextSession

OVERSHOOT_M = 15e-6
K_X = DEFAULT_STIFFNESS[0, 0]
DISPLACEMENT = ["displacement"] * 6


class MissingBox(FakeRemoteBox):
    """A linear-spring box that lands ``OVERSHOOT_M`` (or rad) past every displacement target."""

    def _solve(self, target, modes):
        loaded = np.array([mode == "load" for mode in modes])
        return super()._solve(np.where(loaded, target, target + OVERSHOOT_M), modes)


# -- the correction at the control point --------------------------------------------
def test_the_force_at_the_target_corrects_the_displacement_dofs_only():
    k = np.diag([1e6, 2e6, 1e7, 1e4, 1e4, 1e4])
    k[0, 2] = k[2, 0] = 1e6                                  # x and z coupled
    modes = ["displacement", "displacement", "load", "displacement", "displacement", "displacement"]
    target = [1e-3, 0.0, 500.0, 0.0, 0.0, 0.0]              # z holds 500 N
    measured = [1.01e-3, -2e-6, 3e-5, 1e-6, 0.0, 0.0]
    loads = [1040.0, -4.0, 510.0, 0.01, 0.0, 0.0]
    pose, corrected = at_target(target, modes, measured, loads, k)
    np.testing.assert_allclose(pose, [1e-3, 0.0, 3e-5, 0.0, 0.0, 0.0], rtol=0, atol=1e-15)
    k_xx = 1e6 - 1e6 * 1e6 / 1e7                              # x with z free at its load
    assert corrected[0] == pytest.approx(1040.0 + k_xx * (1e-3 - 1.01e-3))
    assert corrected[1] == pytest.approx(-4.0 + 2e6 * 2e-6)
    assert corrected[2] == 510.0                              # a load DOF: as measured
    np.testing.assert_allclose(condensed_stiffness(k, modes)[2], 0.0)


def test_a_stiffness_that_cannot_correct_is_a_mapping_error():
    with pytest.raises(MappingError, match="6x6"):
        condensed_stiffness(np.eye(5), DISPLACEMENT)
    with pytest.raises(MappingError, match="singular"):
        condensed_stiffness(np.zeros((6, 6)), ["load"] + DISPLACEMENT[1:])


def test_the_mapping_chooses_corrected_by_default_and_refuses_other_words():
    assert default_mapping().force == "corrected"
    spec = {"element_dofs": 2, "transform": {"x": [-1, 1]}}
    assert mapping_from_dict(spec).force == "corrected"
    assert mapping_from_dict({**spec, "force": "measured"}).force == "measured"
    with pytest.raises(MappingError, match="force must be 'corrected' or 'measured'"):
        mapping_from_dict({**spec, "force": "raw"})
    with pytest.raises(MappingError, match="force must be"):
        Mapping(transform=default_mapping().transform, force="Corrected")


# -- binary: the mapping's choice ----------------------------------------------------
def _binary(box, **spec):
    mapping = mapping_from_dict({"element_dofs": 2, "transform": {"x": [-1, 1]}, **spec})
    server = BinaryServer(box, mapping, port=0, policy=AccessPolicy())
    server.start()
    return server


@pytest.mark.parametrize("force, expected_disp, expected_force", [
    ("corrected", 1e-3, K_X * 1e-3),
    ("measured", 1e-3 + OVERSHOOT_M, K_X * (1e-3 + OVERSHOOT_M)),
])
def test_binary_answers_the_force_and_displacement_the_mapping_chooses(force, expected_disp, expected_force):
    box = MissingBox()
    server = _binary(box, force=force)
    try:
        client = BinaryClient(server.port)
        client.send(3, 0.0, 1e-3)
        element_force = client.ask(10)[:2]
        assert element_force == pytest.approx([-expected_force, expected_force], rel=1e-9)
        # d = T⁺·u: the least-squares element displacement (x = d₂ − d₁ of it is the box's x)
        assert client.ask(7)[:2] == pytest.approx([-expected_disp / 2, expected_disp / 2], rel=1e-9)
        assert box.pose[0] == pytest.approx(1e-3 + OVERSHOOT_M)         # the box is where it is
        client.send(99)
        assert client.closed_by_server()
    finally:
        server.stop()


def test_binary_corrects_at_the_box_with_the_scales_and_keeps_a_held_load_as_measured():
    box = MissingBox()
    server = _binary(box, displacement_scale=0.04, force_scale=8.0, held_loads={"z": 2000.0})
    try:
        client = BinaryClient(server.port, header=(2, 2, 2, 0, 1, 0, 0, 0, 2, 0, 256))
        client.send(3, 0.0, 0.025)                                       # 1 mm at the box
        reply = client.ask(10)[:2]
        assert reply[1] == pytest.approx(8.0 * K_X * 1e-3, rel=1e-9)
        assert box.pose[0] == pytest.approx(1e-3 + OVERSHOOT_M)
        assert box.measured()[1][2] == pytest.approx(2000.0)             # z held at its load
        client.send(99)
        assert client.closed_by_server()
    finally:
        server.stop()


def test_openfresco_daq_response_is_the_pair_at_the_trial():
    """With -iMod, OpenFresco corrects with the displacement it is given: the trial, so nothing twice."""
    box = MissingBox()
    server = _binary(box)
    try:
        client = BinaryClient(server.port, header=(2, 0, 0, 0, 0, 2, 0, 0, 2, 0, 256))
        client.send(3, 0.0, 2e-3)
        daq = client.ask(6)[:4]
        assert daq == pytest.approx([-1e-3, 1e-3, -K_X * 2e-3, K_X * 2e-3], rel=1e-9)     # x = d₂ − d₁ = 2 mm
        client.send(99)
        assert client.closed_by_server()
    finally:
        server.stop()


# -- text: the session's choice ----------------------------------------------------
@pytest.fixture
def session():
    session = TextSession(MissingBox(), "127.0.0.1:1")
    assert session.handle("open-session\ts1").startswith("OK")
    return session


def _control_point(session) -> tuple[float, float]:
    reply = session.handle("get-control-point\tcp\tMDL-00-01").split("\t")
    assert reply[:2] == ["OK", "0"]
    triplets = reply[4:]
    values = {(triplets[k], triplets[k + 1]): float(triplets[k + 2]) for k in range(0, 36, 3)}
    return values["x", "displacement"], values["x", "force"]


def _step(session, transaction: str, x: float) -> None:
    assert session.handle(f"propose\t{transaction}\tMDL-00-01\tx\tdisplacement\t{x:.10e}").startswith("OK")
    assert session.handle(f"execute\t{transaction}").endswith("Done")


def test_a_text_session_answers_the_measurement_until_it_asks_for_the_force_at_the_target(session):
    assert session.handle("get-parameter\tg\tMDL-00-01\tforce") == "OK\t0\tg\tMDL-00-01\tforce\tmeasured"
    _step(session, "t1", 1e-3)
    assert _control_point(session) == pytest.approx((1e-3 + OVERSHOOT_M, K_X * (1e-3 + OVERSHOOT_M)))
    assert session.handle("set-parameter\tp\tforce\tcorrected") == "OK\t0\tp\tset-parameter"
    assert session.handle("get-parameter\tg\tMDL-00-01\tforce").endswith("\tcorrected")
    assert _control_point(session) == pytest.approx((1e-3, K_X * 1e-3))      # read from the box
    _step(session, "t2", 2e-3)
    assert _control_point(session) == pytest.approx((2e-3, K_X * 2e-3))      # the step's answer
    assert session.handle("set-parameter\tp\tforce\tmeasured").startswith("OK")
    assert _control_point(session) == pytest.approx((2e-3 + OVERSHOOT_M, K_X * (2e-3 + OVERSHOOT_M)))


def test_a_text_session_keeps_a_load_dof_as_measured(session):
    assert session.handle("set-parameter\tp\tforce\tcorrected").startswith("OK")
    assert session.handle("propose\tt1\tMDL-00-01\tx\tdisplacement\t1.0e-3\tz\tforce\t2.0e+03").startswith("OK")
    assert session.handle("execute\tt1").endswith("Done")
    triplets = session.handle("get-control-point\tcp\tMDL-00-01").split("\t")[4:]
    values = {(triplets[k], triplets[k + 1]): float(triplets[k + 2]) for k in range(0, 36, 3)}
    assert values["z", "force"] == pytest.approx(2000.0)
    assert values["z", "displacement"] == pytest.approx(2000.0 / DEFAULT_STIFFNESS[2, 2])
    assert values["x", "force"] == pytest.approx(K_X * 1e-3)


@pytest.mark.parametrize("value", ["Corrected", "raw", "1"])
def test_a_text_session_refuses_other_force_words_and_keeps_its_choice(session, value):
    reply = session.handle(f"set-parameter\tp\tforce\t{value}")
    assert reply.startswith("NOK\t0\tp\tforce is corrected or measured")
    assert session.handle("get-parameter\tg\tMDL-00-01\tforce").endswith("\tmeasured")


def test_corrected_is_refused_while_the_box_has_no_stiffness():
    box = MissingBox()

    def no_stiffness():
        from backend.gateway.remote_box import RemoteRefused
        raise RemoteRefused("no stiffness: run measure_stiffness or enter one")

    box.stiffness = no_stiffness
    session = TextSession(box, "127.0.0.1:1")
    assert session.handle("open-session\ts1").startswith("OK")
    reply = session.handle("set-parameter\tp\tforce\tcorrected")
    assert reply == "NOK\t0\tp\tno stiffness: run measure_stiffness or enter one"
    assert session.handle("get-parameter\tg\tMDL-00-01\tforce").endswith("\tmeasured")
