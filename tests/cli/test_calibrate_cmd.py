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
import re

import numpy as np
import pytest

import backend.cli as cli
from backend.cli import calibrate_cmd
from control_worker.geometry import ACTUATOR_NAMES, preset
from control_worker.scenarios import start_box
from tests.cli.terminal import run_cli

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
    monkeypatch.setattr(calibrate_cmd, "compute", lambda args, bar=None: document)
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
    (["--pin-errors=-1e-4"], "--pin-errors"),
    (["--pin-errors", "nan"], "--pin-errors"),
    (["--pin-errors", "0.01"], "--pin-errors: Input should be less than or equal to 0.005"),
    (["--gain-errors", "0.5"], "--gain-errors"),
    (["--frame-error", "1e-3"], "--frame-error: expected 2 numbers"),
    (["--frame-error", "1e-3,x"], "--frame-error: expected SIGMA_M,SIGMA_RAD"),
    (["--frame-error", "1e-3,-1e-3"], "--frame-error: σ must be"),
    (["--frame-error", "1e-3,0.1"], "--frame-error: Input should be less"),
    (["--bias", "inf"], "--bias"),
    (["--method", "six"], "--method: expected one of lengths, full"),
    (["--method", "full", "--poses", "3"], "--poses"),
    (["--verification-poses", "0"], "--verification-poses"),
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



UNMODELLED = ["--pin-errors", "5e-4", "--gain-errors", "2e-3", "--frame-error", "1e-3,1e-3", "--bias", "1e-5"]


@pytest.fixture(scope="module")
def full_document():
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert calibrate_cmd.run(_args(*ARGV, *UNMODELLED, "--method", "full", "--poses", "24",
                                       "--verification-poses", "4", "--seed", "1", "--json")) == 0
    return json.loads(out.getvalue())


def test_full_method_json(full_document):
    doc = full_document
    assert doc["method"] == "full" and doc["seed"] == 1
    assert doc["unmodelled_errors"]["pin_sigma_m"] == 5e-4
    assert np.array(doc["verification_poses"]).shape == (4, 6)
    assert len(doc["identification_poses"]) == 24 and doc["identification_rank"] == 48
    assert doc["null_space_dimension"] == 6
    for key in ("recovered_errors", "iterations", "sensitivity", "rank", "condition_number",
                "max_error_percent_full_stroke_before", "max_error_percent_full_stroke_after",
                "mean_crosstalk_after", "calibrated_initial_lengths_m", "recovery_error_m"):
        assert key in doc
    parameters = doc["parameters"]
    assert len(parameters) == 54 and all({"name", "true", "identified", "identifiable"} <= set(p)
                                          for p in parameters)
    hidden = {p["name"] for p in parameters if not p["identifiable"]}
    assert hidden == {p["name"] for p in parameters if p["name"].startswith(("base_pin_", "instrument_frame_"))}
    gains = [p for p in parameters if p["name"].startswith("lvdt_gain_")]
    np.testing.assert_allclose([p["identified"] for p in gains], [p["true"] for p in gains], atol=5e-4)
    after = np.array(doc["max_error_percent_full_stroke_verification"])
    before = np.array(doc["max_error_percent_full_stroke_verification_before"])
    assert np.all(after <= 0.05) and np.max(before) > 0.1


def test_full_method_table(full_document, capsys, monkeypatch):
    monkeypatch.setattr(calibrate_cmd, "compute", lambda args, bar=None: full_document)
    assert calibrate_cmd.run(_args(*ARGV, "--method", "full")) == 0
    out = capsys.readouterr().out
    for text in ("method full", "held-out verification: 4 combined poses", "24 D-optimal poses",
                 "null space dimension 6", "24 parameters identifiable only within that gauge"):
        assert text in out


def test_lengths_method_reports_its_six_parameters(document):
    assert document["method"] == "lengths"
    assert [p["name"] for p in document["parameters"]] == [f"initial_length_{n}" for n in ACTUATOR_NAMES]
    np.testing.assert_allclose([p["true"] for p in document["parameters"]], INJECTED)
    assert len(document["verification_poses"]) == 12
    assert np.all(np.array(document["max_error_percent_full_stroke_verification"]) <= 0.05)


def _interrupted_mid_move(monkeypatch) -> list:
    """``calibrate_cmd.start_box`` whose box is interrupted (as Ctrl-C does) half way through the
    ramp of the third step; the runner it started, in the list returned."""
    started = []

    def start(config, settings):
        runner = start_box(config, settings)
        daq, tick = runner.daq, runner.daq.tick

        def ticking():
            time_s = tick()
            if runner.step_count == 2 and runner.activity is not None and runner.substep == 200:
                raise KeyboardInterrupt
            return time_s

        daq.tick = ticking
        started.append(runner)
        return runner

    monkeypatch.setattr(calibrate_cmd, "start_box", start)
    return started


def test_an_interrupt_mid_move_holds_the_box_where_it_is(monkeypatch, capsys):
    """The plant's true pose after the interrupt: the box comes to rest where it was stopped
    (the servo's lag takes it on a little, then less than 1 µm in the last 0.1 s of 0.5 s);
    a move left running would refuse the hold (``ControllerBusy``)."""
    started = _interrupted_mid_move(monkeypatch)
    assert calibrate_cmd.run(_args(*ARGV)) == 130
    captured = capsys.readouterr()
    assert captured.out == ""
    assert re.fullmatch(r"lbcb-om calibrate: interrupted after 1 of 97 stops; the box holds\n", captured.err)
    runner = started[0]
    del runner.daq.tick                              # the DAQ's own tick again
    assert runner.activity is None and runner.phase == "idle"
    box = runner.daq.box
    stopped = np.array(box.pose)
    runner.hold(400)
    late = np.array(box.pose)
    runner.hold(100)
    assert np.max(np.abs(late - stopped)[:3]) < 0.5e-3
    assert np.max(np.abs(np.array(box.pose) - late)[:3]) < 1e-6


def test_ctrl_c_on_a_terminal_draws_then_stops_with_one_line_and_exit_130():
    """``lbcb-om calibrate`` in a child process, stderr on a pseudo-terminal: its bar names the
    phase and the stop and shows the time left; SIGINT once the third stop is reached."""
    finished = run_cli(ARGV, interrupt_when=lambda err: "verification before: stop 3 of 19" in err)
    assert finished.interrupted and finished.returncode == 130
    assert finished.stdout == "" and "Traceback" not in finished.stderr
    assert "left" in finished.stderr and "elapsed" in finished.stderr
    assert re.search(r"lbcb-om calibrate: interrupted after \d+ of 97 stops; the box holds", finished.stderr)
