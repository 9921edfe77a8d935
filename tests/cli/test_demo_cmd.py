"""``lbcb-om demo --scenario attach-and-balance`` through its own parser and ``run``:
the RC pier attached where a mis-built box rests askew, then the safe start."""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import pytest

from backend.cli import demo_cmd
from control_worker.scenarios import SKEWED_REST_STROKES_M, TABLE_4_6_LENGTH_ERRORS_M


def _run(*argv) -> str:
    parser = argparse.ArgumentParser(prog="lbcb-om")
    demo_cmd.add_parser(parser.add_subparsers(dest="command", required=True))
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert demo_cmd.run(parser.parse_args(list(argv))) == 0
    return out.getvalue()


@pytest.fixture(scope="module")
def document() -> dict:
    text = _run("demo", "--scenario", "attach-and-balance", "--json")
    assert text.count("\n") == 1                       # one JSON document
    return json.loads(text)


def test_attach_and_balance_json_keys(document):
    assert document["scenario"] == "attach-and-balance"
    assert document["specimen"] == "rc-pier"
    for key in ("max_motion_at_pressure_on_m", "max_force_change_at_pressure_on_n",
                "max_rotation_at_pressure_on_rad", "max_force_reading_before_pressure_n",
                "attach_event", "nominal_zero_loads", "final_loads"):
        assert key in document
    assert document["initial_length_errors_m"] == list(TABLE_4_6_LENGTH_ERRORS_M)
    assert document["rest_strokes_m"] == list(SKEWED_REST_STROKES_M)
    assert document["final_pressure"] == "high"


def test_attach_and_balance_figures(document):
    event = document["attach_event"]
    assert event["event"] == "attach" and event["time_s"] > 0 and len(event["pose"]) == 6
    assert document["max_force_reading_before_pressure_n"] < 20.0       # load-cell noise σ 2 N
    assert document["max_motion_at_pressure_on_m"] < 0.05e-3
    assert document["max_force_change_at_pressure_on_n"] < 1e3
    assert abs(document["nominal_zero_loads"][2]) > 10e3   # the zero it no longer has


def test_attach_and_balance_table():
    text = _run("demo", "--scenario", "attach-and-balance")
    assert "specimen attached at t = 0.500 s" in text
    assert "platform moved at most" in text


def test_procedures_and_step_scenarios_are_both_offered():
    parser = argparse.ArgumentParser(prog="lbcb-om")
    demo_cmd.add_parser(parser.add_subparsers(dest="command", required=True))
    assert parser.parse_args(["demo", "--scenario", "aluminum-lateral"]).scenario == "aluminum-lateral"
    with contextlib.redirect_stderr(io.StringIO()), pytest.raises(SystemExit):
        parser.parse_args(["demo", "--scenario", "no-such-scenario"])
