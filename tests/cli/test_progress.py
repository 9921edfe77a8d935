"""The long commands' progress bar (``backend/cli/progress.py``) and ``lbcb-om hybrid run`` on a terminal.

In process: a bar is drawn only on a terminal and not when quiet, counts what is
done either way, puts phases end to end, and leaves stdout as it is. In a child
process with stderr on a pseudo-terminal (``tests/cli/terminal.py``): the hybrid
run's bar shows the model and the time left, stdout is what it is with stderr
a pipe, ``--json`` draws nothing, and Ctrl-C stops the run with the box held.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path

import pytest

from backend.cli.progress import EXIT_INTERRUPTED, Phases, ProgressBar, progress_bar, say_interrupted, shows_progress
from tests.cli.terminal import run_cli

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "hybrid"
ELASTIC = str(EXAMPLES / "sdof-elastic" / "model.json")
EXPERIMENTAL = str(EXAMPLES / "sdof-experimental" / "model.json")
DAMPER = str(EXAMPLES / "sdof-damper-experimental" / "model.json")          # a continuous section


class Terminal(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self) -> bool:
        return True


def test_a_bar_is_drawn_only_on_a_terminal_and_not_when_quiet():
    assert shows_progress(stream=Terminal()) and not shows_progress(quiet=True, stream=Terminal())
    assert not shows_progress(stream=io.StringIO())
    for stream, drawn in ((Terminal(), True), (Terminal(), False), (io.StringIO(), False)):
        quiet = not drawn and isinstance(stream, Terminal)
        with progress_bar("counting sheep", total=4, quiet=quiet, stream=stream) as bar:
            for _ in range(3):
                bar.advance()
        assert bar.shown is drawn and (bar.completed, bar.total) == (3, 4)     # counted, drawn or not
        text = stream.getvalue()
        assert (("counting sheep" in text) and ("3/4" in text) and ("left" in text)) is drawn
        assert drawn or text == ""


def test_print_puts_the_command_output_on_stdout_alike_with_or_without_a_bar(capsys):
    for stream in (Terminal(), io.StringIO()):
        with progress_bar("bench", total=2, stream=stream) as bar:
            bar.print("kinematics\n  fk_us_per_call 1.4")
            bar.advance()
            bar.print("sim")
        assert capsys.readouterr().out == "kinematics\n  fk_us_per_call 1.4\nsim\n"
        assert ("kinematics" in stream.getvalue()) is False      # nothing of stdout went to the bar's stream


def test_phases_put_each_phase_after_the_ones_before_at_its_own_count():
    bar = ProgressBar(None, None)
    phases = Phases(bar, {"verify": 19, "calibrate": 9, "verify again": 19})
    assert (bar.completed, bar.total) == (0, 47)
    phases.callback("verify")(5, 19, "stop 6")
    assert (bar.completed, bar.total) == (5, 47)
    calibrate = phases.callback("calibrate")
    calibrate(0, 9, "iteration 1")                 # verify is over, at its 19
    assert (bar.completed, bar.total) == (19, 47)
    terminal = Terminal()
    with progress_bar("calibrate", total=47, stream=terminal) as drawn:
        Phases(drawn, {"verify": 19, "calibrate": 9}).callback("calibrate")(3, 9, "iteration 1: stop 4 of 9")
    assert "calibrate: iteration 1: stop 4 of 9" in terminal.getvalue() and "22/28" in terminal.getvalue()
    calibrate(12, 18, "iteration 2")               # a second iteration grows the total
    assert (bar.completed, bar.total) == (31, 56)
    calibrate(18, 18, "done")
    phases.callback("verify again")(19, 19, "done")
    assert bar.completed == bar.total == 56
    with pytest.raises(ValueError, match="unknown phase 'identify'"):
        phases.callback("identify")


def test_say_interrupted_is_one_line_and_exit_130():
    stream = io.StringIO()
    assert say_interrupted("hybrid", "after 3 of 9 steps; the box holds", stream) == EXIT_INTERRUPTED == 130
    assert stream.getvalue() == "lbcb-om hybrid: interrupted after 3 of 9 steps; the box holds\n"


def _without_wall_time(text: str) -> str:
    return "\n".join(line for line in text.splitlines() if not line.strip().startswith("wall time"))


def test_hybrid_run_draws_its_bar_on_a_terminal_and_stdout_is_unchanged():
    argv = ["hybrid", "run", ELASTIC, "--steps", "400"]
    on_terminal, piped = run_cli(argv), run_cli(argv, terminal=False)
    assert on_terminal.returncode == piped.returncode == 0
    assert "sdof-elastic" in on_terminal.stderr and "400/400" in on_terminal.stderr
    assert "left" in on_terminal.stderr and "elapsed" in on_terminal.stderr
    assert piped.stderr == ""                                   # a pipe: no bar
    assert "peak displacement" in on_terminal.stdout
    assert _without_wall_time(on_terminal.stdout) == _without_wall_time(piped.stdout)


def _timeless(document: dict) -> dict:
    summary = {k: v for k, v in document["summary"].items() if k not in ("wall_s", "steps_per_s")}
    return {**document, "summary": summary}


def test_hybrid_run_json_draws_no_bar_even_on_a_terminal():
    argv = ["hybrid", "run", ELASTIC, "--steps", "200", "--json"]
    on_terminal, piped = run_cli(argv), run_cli(argv, terminal=False)
    assert on_terminal.returncode == piped.returncode == 0
    assert on_terminal.stderr == piped.stderr == ""
    first, second = json.loads(on_terminal.stdout), json.loads(piped.stdout)
    assert "interrupted" not in first and _timeless(first) == _timeless(second)


def _steps_done(stderr: str, total: int) -> int:
    """The bar's latest step count."""
    counts = re.findall(rf"(\d+)/{total}", stderr)
    return int(counts[-1]) if counts else 0


@pytest.mark.parametrize("model, argv, total", [
    (EXPERIMENTAL, [], 3999),                              # ramp-hold at every step
    (DAMPER, ["--steps", "2000"], 2000),                   # one continuous trajectory
], ids=["ramp-hold", "continuous"])
def test_ctrl_c_stops_a_hybrid_run_with_the_box_held_and_the_steps_done_summarised(model, argv, total):
    """SIGINT once the bar shows 100 steps committed. The box's motion over the 0.5 s after
    comes from the plant's true pose (``SimulatedSite.held_motion``): a box stopped mid-ramp
    comes to rest within ~0.2 s (the servo's lag), so over the last 0.1 s it moves less than
    1 µm; one still moving would refuse the hold (the command would exit 2)."""
    finished = run_cli(["hybrid", "run", model, *argv], interrupt_when=lambda err: _steps_done(err, total) >= 100)
    assert finished.interrupted and finished.returncode == 130
    assert "Traceback" not in finished.stderr and "Traceback" not in finished.stdout
    message = re.search(rf"lbcb-om hybrid: interrupted after (\d+) of {total} steps; the box holds", finished.stderr)
    assert message, finished.stderr[-500:]
    done = int(message.group(1))
    assert 100 <= done < total
    out = finished.stdout
    assert "peak displacement" in out and f"interrupted after {done} of {total} steps" in out
    held = re.search(r"column: (\w+), moved ([\d.]+) mm and ([\d.]+) mrad in the 0.5 s after, "
                     r"([\d.]+) µm in its last 0.1 s", out)
    assert held, out
    assert held.group(1) == "idle"
    assert float(held.group(2)) < 0.5 and float(held.group(4)) < 1.0
