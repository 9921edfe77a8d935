"""``lbcb-om hybrid``: run, validate, schema; the two SDOF examples agree.

The examples' runs are truncated to the first 6 s of El Centro (600 steps),
which hold the peak response (44 mm at 5.2 s): ~5 s of wall time for the
experimental one.
"""

from __future__ import annotations

import contextlib
import io
import json
import socket
from pathlib import Path

import numpy as np
import pytest

from backend.cli import main

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "hybrid"
ELASTIC = EXAMPLES / "sdof-elastic" / "model.json"
EXPERIMENTAL = EXAMPLES / "sdof-experimental" / "model.json"
STEPS = 600


def _closed_port() -> int:
    """A loopback port nothing listens on."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _run_json(capsys, *argv) -> dict:
    assert main(["hybrid", "run", *map(str, argv), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def experimental_run():
    """The experimental example's first 600 steps (one run for the module)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["hybrid", "run", str(EXPERIMENTAL), "--json", "--steps", str(STEPS)]) == 0
    return json.loads(out.getvalue())


def test_json_has_the_steps_the_dofs_and_one_displacement_per_step_and_dof(capsys):
    document = _run_json(capsys, ELASTIC, "--steps", 50)
    assert document["steps"] == 50 and document["dt"] == 0.01 and document["dofs"] == ["x"]
    assert len(document["displacement"]) == 50 and all(len(row) == 1 for row in document["displacement"])
    summary = document["summary"]
    assert summary["peak_displacement_m"]["x"] == pytest.approx(np.max(np.abs(document["displacement"])))
    assert summary["peak_restoring_force_n"]["x"] == pytest.approx(1.0e6 * summary["peak_displacement_m"]["x"])
    assert summary["mean_iterations"] is None and summary["max_iterations"] is None   # nothing experimental
    assert summary["wall_s"] > 0 and summary["steps_per_s"] > 0
    assert document["error"] is None
    assert document["model"]["integrator"]["steps"] == 50        # the model run, saved with it
    assert Path(document["model"]["ground_motion"]["components"][0]["file"]).is_absolute()


def test_the_experimental_column_gives_the_elastic_spring_response(capsys, experimental_run):
    """Within the control error: the box converges within its stroke tolerance
    (20 µm on X) and the I-modification (Eq. 2.11) brings the measured force back
    to the target; what is left is load-cell noise and the residual of the
    correction, 0.15 % of the peak as measured. 0.5 % allowed; without Eq. 2.11
    the histories differ by 4.5 %."""
    elastic = np.array(_run_json(capsys, ELASTIC, "--steps", STEPS)["displacement"])[:, 0]
    experimental = np.array(experimental_run["displacement"])[:, 0]
    peak = np.max(np.abs(elastic))
    assert 0.040 < peak < 0.048                       # the 0.5 s oscillator's response to El Centro
    assert np.max(np.abs(experimental - elastic)) <= 0.005 * peak
    summary = experimental_run["summary"]
    assert summary["mean_iterations"] == 0 and summary["max_iterations"] == 0      # no DOF in load control
    model = json.loads(EXPERIMENTAL.read_text())["substructures"][0]["mapping"]
    assert model["displacement_scale"] * peak < 2.5e-3        # at the box: under 2.5 mm, elastic, far from 50 mm


def test_the_readable_output_is_a_summary_table(capsys):
    assert main(["hybrid", "run", str(ELASTIC), "--steps", "20"]) == 0
    captured = capsys.readouterr()
    assert "peak displacement" in captured.out and "steps/s" in captured.out
    assert captured.err == ""                  # stderr is no terminal here: no progress bar


@pytest.mark.parametrize("change, message", [
    (lambda m: m.update(colour="red"), "colour: unknown key"),
    (lambda m: m["integrator"].update(alpha=-0.5), "integrator.alpha"),
    (lambda m: m["substructures"][0].update(site={"kind": "local"}), "local site is the backend's own worker"),
    (lambda m: m["substructures"][0].update(site={"kind": "text", "host": "127.0.0.1", "port": _closed_port()}),
     "cannot reach the text gateway"),
])
def test_a_bad_model_is_one_line_exit_2_and_nothing_run(tmp_path, capsys, change, message):
    model = json.loads(EXPERIMENTAL.read_text())
    model["ground_motion"]["components"][0]["file"] = str(
        (EXPERIMENTAL.parent / model["ground_motion"]["components"][0]["file"]).resolve())
    change(model)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(model))
    assert main(["hybrid", "run", str(path), "--json"]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert message in captured.err and len(captured.err.strip().splitlines()) == 1


def test_a_missing_or_unparsable_file_or_too_many_steps_is_refused(tmp_path, capsys):
    assert main(["hybrid", "run", str(tmp_path / "absent.json")]) == 2
    (tmp_path / "broken.json").write_text("{")
    assert main(["hybrid", "validate", str(tmp_path / "broken.json")]) == 2
    assert main(["hybrid", "run", str(ELASTIC), "--steps", "4001"]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "cannot read" in captured.err and "cannot parse" in captured.err
    assert "integrator.steps: 4001 > the 3999 steps" in captured.err


def test_a_run_the_site_refuses_stops_there_with_exit_1(tmp_path, capsys):
    """El Centro ×50 asks the box for more than its 10 mm step increment: the
    step is refused, nothing after it runs, the steps before it are reported."""
    model = json.loads(EXPERIMENTAL.read_text())
    component = model["ground_motion"]["components"][0]
    component["file"] = str((EXPERIMENTAL.parent / component["file"]).resolve())
    component["scale"] = 50.0
    path = tmp_path / "model.json"
    path.write_text(json.dumps(model))
    assert main(["hybrid", "run", str(path), "--json", "--steps", "400"]) == 1
    captured = capsys.readouterr()
    document = json.loads(captured.out)
    assert 0 < document["steps"] < 400 and len(document["displacement"]) == document["steps"]
    assert "refused" in document["error"] and f"step {document['steps'] + 1} failed" in captured.err


def test_validate_and_schema(capsys):
    assert main(["hybrid", "validate", str(EXPERIMENTAL)]) == 0
    out = capsys.readouterr().out
    assert "valid" in out and "3999 steps of 0.01 s" in out and "column (experimental)" in out
    assert main(["hybrid", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert {"dofs", "mass", "integrator", "ground_motion", "substructures"} <= set(schema["properties"])


def test_the_documented_schema_is_the_model_files(capsys):
    """docs/hybrid-model.schema.json is what ``lbcb-om hybrid schema`` prints; after a
    change to the model file: ``lbcb-om hybrid schema > docs/hybrid-model.schema.json``."""
    assert main(["hybrid", "schema"]) == 0
    documented = json.loads((EXAMPLES.parents[1] / "docs" / "hybrid-model.schema.json").read_text())
    assert json.loads(capsys.readouterr().out) == documented
