"""``lbcb-om calibrate`` through its own parser (``calibrate_cmd.add_parser``) and ``run``.

One noise-free JSON run for the module carries the acceptance figures; the
table is checked on that run's document. Bad input is refused before any
motion, with nothing on stdout, and through :func:`backend.cli.main` with
exit status 2.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json

import numpy as np
import pytest

import backend.cli as cli
from backend.cli import calibrate_cmd
from control_worker.geometry import ACTUATOR_NAMES, preset

INJECTED = [0.873e-3, -0.861e-3, 0.260e-3, 0.110e-3, 2.268e-3, 1.220e-3]     # Table 4.6, m
ARGV = ["calibrate", "--preset", "fifth-scale-left", "--inject-errors", ",".join(map(repr, INJECTED))]


def _args(*argv):
    parser = argparse.ArgumentParser(prog="lbcb-om")
    calibrate_cmd.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(list(argv))


@pytest.fixture(scope="module")
def document():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert calibrate_cmd.run(_args(*ARGV, "--noise", "0", "--json")) == 0
    assert out.getvalue().count("\n") == 1                    # one JSON document
    return json.loads(out.getvalue())


def test_json_document(document):
    for key in ("recovered_errors", "iterations", "iteration_history", "sensitivity", "rank",
                "condition_number", "max_error_percent_full_stroke_before",
                "max_error_percent_full_stroke_after", "mean_crosstalk_before", "mean_crosstalk_after",
                "crosstalk_before", "crosstalk_after", "calibrated_initial_lengths_m"):
        assert key in document
    assert document["noise_m"] == 0 and document["specimen"] == "none"
    assert np.array(document["sensitivity"]).shape == (4, 6, 6)
    for key in ("crosstalk_before", "crosstalk_after"):
        assert np.array(document[key]).shape == (6, 6)
    assert document["rank"] == 6 and 5 < document["condition_number"] < 45
    history = document["iteration_history"]
    assert len(history) == document["iterations"] <= 3
    assert all(len(it["increment_m"]) == 6 and it["error_norm"] >= 0 for it in history)
    np.testing.assert_allclose(np.sum([it["increment_m"] for it in history if it["applied"]], axis=0),
                               document["recovered_errors"], atol=1e-15)
    nominal = preset("fifth-scale-left").initial_lengths_m
    np.testing.assert_allclose(document["calibrated_initial_lengths_m"],
                               nominal + document["recovered_errors"], rtol=0, atol=1e-15)


def test_acceptance_figures(document):
    np.testing.assert_allclose(document["recovered_errors"], INJECTED, atol=1e-5)       # ≤ 0.01 mm
    after = np.array(document["max_error_percent_full_stroke_after"])
    assert after.shape == (6,) and np.all(after <= 0.1)
    assert document["mean_crosstalk_after"] <= 0.2 * document["mean_crosstalk_before"]


def test_table(document, capsys, monkeypatch):
    monkeypatch.setattr(calibrate_cmd, "compute", lambda args: document)
    assert calibrate_cmd.run(_args(*ARGV)) == 0
    out, err = capsys.readouterr()
    assert err == ""
    for text in ("×10⁻³ mm/mm", "path 1: X1 +45.720  X2 +45.720 mm", "rank 6", "injected [mm]",
                 "recovered [mm]", "x [mm]", "rz [deg]", "Table 4.7", "Table 4.8", "% full stroke",
                 "mean |crosstalk|", *("ε" + n for n in ACTUATOR_NAMES)):
        assert text in out
    assert "2.2680" in out and "-25.481" in out               # Z2 error in mm, Su in ×10⁻³ mm/mm
    rows = [line for line in out.splitlines() if line.split()[:1] in (["X1"], ["Z3"])]
    assert len(rows) == 2 and len({len(r) for r in rows}) == 1


BAD_INPUT = [
    (["--inject-errors", "0,0,0,0,0"], "expected 6"),
    (["--inject-errors", "0,0,zero,0,0,0"], "not all numbers"),
    (["--inject-errors", "0,0,nan,0,0,0"], "finite"),
    (["--inject-errors", "0,0,0.03,0,0,0"], "20 mm"),
    (["--noise=-1e-5"], "--noise"),
    (["--noise", "inf"], "--noise"),
    (["--preset", "sixth-scale"], "unknown preset"),
]


@pytest.mark.parametrize("extra, message", BAD_INPUT, ids=[m for _, m in BAD_INPUT])
def test_bad_input(extra, message, capsys):
    with pytest.raises(ValueError, match=message):
        calibrate_cmd.run(_args(*ARGV, *extra, "--json"))
    assert capsys.readouterr().out == ""


def test_bad_input_through_main_exits_2(capsys, monkeypatch):
    if calibrate_cmd not in cli._COMMANDS:
        monkeypatch.setattr(cli, "_COMMANDS", (*cli._COMMANDS, calibrate_cmd))
    assert cli.main([*ARGV, "--inject-errors", "0,0,0.03,0,0,0"]) == 2
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1 and "lbcb-om calibrate: error" in err
    with pytest.raises(SystemExit) as exc:
        cli.main([*ARGV, "--seed", "one"])
    assert exc.value.code == 2 and capsys.readouterr().out == ""
