"""The text protocol's numbers are plain decimals only, and a propose retried with
its transaction id is answered as the coordinator expects (DESIGN §7A).

A value such as ``1_0e-4`` is not what a coordinator meant to send (Python's
``float`` reads it as 1e-3): every spelling other than a plain decimal number is
refused with NOK and moves nothing. A coordinator that resends a propose it got
no answer to (same id, same content) gets its ``Accepted`` again and the
proposal stays executable; a retry with other content while it is pending is
refused and leaves the pending one as it was; after a refusal the id may be
proposed anew.
"""

from __future__ import annotations

import pytest

from backend.gateway.text_protocol import TextSession, parse_value, ProtocolError
from fakes import FakeRemoteBox

PROPOSE = "propose\tt1\tMDL-00-01\tx\tdisplacement\t"


@pytest.fixture
def box():
    return FakeRemoteBox()


@pytest.fixture
def session(box):
    session = TextSession(box, "127.0.0.1:1")
    assert session.handle("open-session\ts1").startswith("OK")
    return session


NOT_PLAIN_DECIMALS = ["1_0e-4", "1_000", "1e1_0", "nan", "NaN", "-nan", "inf", "+Inf", "infinity",
                      "-INFINITY", "iNfInItY", "0x10", "1e", "e3", ".", "+", "1.0e+", "--1", "1.0.0", "1e3.5",
                      "1d3", "١"]


@pytest.mark.parametrize("text", NOT_PLAIN_DECIMALS)
def test_only_plain_decimal_numbers_are_values(text):
    with pytest.raises(ProtocolError, match="not a plain decimal number"):
        parse_value(text, "t1")


@pytest.mark.parametrize("text, value", [("1", 1.0), ("-2.5", -2.5), ("+3.", 3.0), (".5", 0.5),
                                         ("1.0000000000e-03", 1e-3), ("2.5000000000E-03", 2.5e-3),
                                         ("-7e+2", -700.0), ("0", 0.0), ("00012", 12.0)])
def test_plain_decimals_read_exactly(text, value):
    assert parse_value(text, "t1") == value


def test_a_value_with_an_underscore_is_refused_and_moves_nothing(session, box):
    reply = session.handle(PROPOSE + "1_0e-4")
    assert reply.startswith("NOK\t0\tt1\t") and "1_0e-4" in reply
    assert session.handle("execute\tt1").startswith("NOK")
    assert box.steps == []


def test_a_value_too_large_for_a_float_is_refused(session, box):
    assert session.handle(PROPOSE + "1e400").startswith("NOK\t0\tt1\tvalue 1e400 is not finite")
    assert box.steps == []


def test_a_retried_propose_with_the_same_content_is_accepted_again_and_executes_once(session, box):
    assert session.handle(PROPOSE + "1.0e-3") == "OK\t0\tt1\tpropose\tAccepted"
    assert session.handle(PROPOSE + "1.0e-3") == "OK\t0\tt1\tpropose\tAccepted"
    assert session.handle("execute\tt1") == "OK\t0\tt1\texecute\tDone"
    assert [target[0] for target, _ in box.steps] == [1e-3]


def test_a_retry_with_other_content_while_pending_is_refused_and_the_pending_one_stays(session, box):
    assert session.handle(PROPOSE + "1.0e-3").startswith("OK")
    reply = session.handle(PROPOSE + "2.0e-3")
    assert reply.startswith("NOK\t0\tt1\t") and "pending with other content" in reply
    assert session.handle("execute\tt1") == "OK\t0\tt1\texecute\tDone"
    assert [target[0] for target, _ in box.steps] == [1e-3]


def test_a_refused_propose_may_be_proposed_anew_under_its_id(session, box):
    assert session.handle(PROPOSE + "3.0e-2").startswith("NOK")           # outside the ±25.4 mm band
    assert session.handle(PROPOSE + "3.0e-2").startswith("NOK")           # the same: refused again
    assert session.handle("execute\tt1").startswith("NOK\t0\tt1\ttransaction t1 was refused")
    assert session.handle(PROPOSE + "1.0e-3") == "OK\t0\tt1\tpropose\tAccepted"
    assert session.handle("execute\tt1") == "OK\t0\tt1\texecute\tDone"
    assert [target[0] for target, _ in box.steps] == [1e-3]


def test_another_id_while_one_is_pending_is_refused_and_both_ids_stay_usable(session, box):
    assert session.handle(PROPOSE + "1.0e-3").startswith("OK")
    assert session.handle("propose\tt2\tMDL-00-01\tx\tdisplacement\t2.0e-3").startswith("NOK\t0\tt2\t")
    assert session.handle("execute\tt1").startswith("OK")
    assert session.handle("propose\tt2\tMDL-00-01\tx\tdisplacement\t2.0e-3").startswith("OK")
    assert session.handle("execute\tt2").startswith("OK")
    assert [target[0] for target, _ in box.steps] == [1e-3, 2e-3]


def test_a_retry_is_recognised_by_its_values_not_their_spelling(session, box):
    assert session.handle(PROPOSE + "1.0e-3").startswith("OK")
    assert session.handle(PROPOSE + "1.0000000000e-03") == "OK\t0\tt1\tpropose\tAccepted"
    assert session.handle(PROPOSE + "1_0e-4").startswith("NOK")             # malformed: the pending one stays
    assert session.handle("execute\tt1") == "OK\t0\tt1\texecute\tDone"
    assert len(box.steps) == 1
