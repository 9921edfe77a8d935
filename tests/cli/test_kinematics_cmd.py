"""``lbcb-om kinematics`` run in-process through :func:`backend.cli.main`.

Numbers are compared with :class:`Kinematics` itself at 1e-12 (the JSON round
trip of a float is exact; the slack covers the solver's 1e-12 m stop only where
a pose is solved). The table is checked for units in headers and mm/deg values.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from backend.cli import main
from control_worker.geometry import ACTUATOR_NAMES, preset
from control_worker.kinematics import Kinematics

PRESET = "fifth-scale-left"
POSE = [-0.01, 0.005, 0.002, 0.01, -0.02, 0.015]
PATH1 = [0.04572, 0.04572, 0, 0, 0, 0]  # report Table 4.1, path 1


def _csv(values) -> str:
    return ",".join(repr(float(v)) for v in values)


def _run(capsys, *argv):
    code = main(["kinematics", "--preset", PRESET, *argv])
    out, err = capsys.readouterr()
    return code, out, err


def _check_result(result: dict, kin: Kinematics) -> None:
    assert set(result) == {"pose", "lengths", "strokes", "within_stroke_limits"}
    assert all(len(result[k]) == 6 for k in ("pose", "lengths", "strokes"))
    assert isinstance(result["within_stroke_limits"], bool)
    np.testing.assert_allclose(kin.inverse(result["pose"]), result["strokes"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.subtract(result["lengths"], result["strokes"]), kin.l0,
                               rtol=0, atol=1e-15)


def test_pose_json(capsys):
    code, out, err = _run(capsys, f"--pose={_csv(POSE)}", "--json")
    assert (code, err) == (0, "")
    result = json.loads(out)  # exactly one JSON document
    kin = Kinematics(preset(PRESET))
    _check_result(result, kin)
    assert result["pose"] == POSE
    np.testing.assert_allclose(result["strokes"], kin.inverse(POSE), rtol=0, atol=1e-15)
    assert result["within_stroke_limits"] is True


def test_strokes_json_and_control_point(capsys):
    code, out, _ = _run(capsys, "--strokes", _csv(PATH1), "--json")
    assert code == 0
    result = json.loads(out)
    _check_result(result, Kinematics(preset(PRESET)))
    assert result["strokes"] == PATH1
    assert result["pose"][0] == pytest.approx(-0.049084, abs=2e-4)  # report Table 4.2
    code, out, _ = _run(capsys, "--strokes", _csv(PATH1), "--control-point", "0,0,0.3", "--json")
    moved = json.loads(out)
    _check_result(moved, Kinematics(preset(PRESET), (0, 0, 0.3)))
    assert moved["pose"][3:] == pytest.approx(result["pose"][3:], abs=1e-12)  # same rotation


def test_pose_outside_limits_is_flagged(capsys):
    code, out, _ = _run(capsys, "--pose", "0.08,0,0,0,0,0", "--json")
    assert code == 0 and json.loads(out)["within_stroke_limits"] is False


def test_batch_json_keeps_order(capsys, tmp_path):
    items = [{"pose": POSE}, {"strokes": PATH1}, {"pose": [0.08, 0, 0, 0, 0, 0]},
             {"strokes": [0, 0, 0, 0, 0.0127, -0.0127]}]
    path = tmp_path / "batch.json"
    path.write_text(json.dumps(items))
    code, out, err = _run(capsys, "--batch", str(path), "--json")
    assert (code, err) == (0, "")
    results = json.loads(out)
    assert isinstance(results, list) and len(results) == len(items)
    kin = Kinematics(preset(PRESET))
    for item, result in zip(items, results):
        _check_result(result, kin)
        key = next(iter(item))
        assert result[key] == item[key]
    assert [r["within_stroke_limits"] for r in results] == [True, True, False, True]


def test_empty_batch(capsys, tmp_path):
    path = tmp_path / "empty.json"
    path.write_text("[]")
    assert _run(capsys, "--batch", str(path), "--json")[:2] == (0, "[]\n")


def test_pose_table(capsys):
    code, out, err = _run(capsys, "--strokes", _csv(PATH1))
    assert (code, err) == (0, "")
    for header in ("x [mm]", "y [mm]", "z [mm]", "rx [deg]", "ry [deg]", "rz [deg]",
                   "length [mm]", "stroke [mm]", "limit [mm]", *ACTUATOR_NAMES):
        assert header in out
    assert "-49.1" in out  # x in mm, as in the report
    assert "45.720" in out and "50.800" in out
    assert "within stroke limits: yes" in out
    lines = out.splitlines()
    stroke_rows = [line for line in lines if line.split()[:1] in ([n] for n in ACTUATOR_NAMES)]
    assert len(stroke_rows) == 6 and len({len(r) for r in stroke_rows}) == 1  # aligned


def test_batch_table(capsys, tmp_path):
    path = tmp_path / "batch.json"
    path.write_text(json.dumps([{"pose": POSE}, {"strokes": PATH1}, {"pose": [0.08] + [0] * 5}]))
    code, out, _ = _run(capsys, "--batch", str(path))
    assert code == 0
    lines = out.splitlines()
    assert "x [mm]" in lines[0] and "rz [deg]" in lines[0] and "Z3 [mm]" in lines[0]
    rows = lines[1:4]
    assert [r.split()[0] for r in rows] == ["0", "1", "2"]
    assert len({len(r) for r in rows}) == 1
    assert rows[2].endswith("NO") and rows[0].endswith("yes")
    assert "45.720" in rows[1]


def _batch(tmp_path, text: str) -> str:
    path = tmp_path / "batch.json"
    path.write_text(text)
    return str(path)


ERROR_CASES = [
    ("count", lambda p: ["--pose", "0,0,0,0,0"], "expected 6"),
    ("too many", lambda p: ["--strokes", "0,0,0,0,0,0,0"], "expected 6"),
    ("not numbers", lambda p: ["--pose", "0,0,zero,0,0,0"], "not all numbers"),
    ("empty value", lambda p: ["--pose", "0,,0,0,0,0"], "not all numbers"),
    ("nan", lambda p: ["--pose", "0,0,nan,0,0,0"], "finite"),
    ("inf", lambda p: ["--strokes", "0,0,0,0,0,inf"], "finite"),
    ("control point", lambda p: ["--control-point", "0,0", "--pose", "0,0,0,0,0,0"], "--control-point"),
    ("unreachable", lambda p: ["--strokes", "10,0,0,0,0,0"], "did not converge"),
    ("missing file", lambda p: ["--batch", str(p / "nope.json")], "cannot read"),
    ("bad json", lambda p: ["--batch", _batch(p, "[{pose: 1}")], "not valid JSON"),
    ("not a list", lambda p: ["--batch", _batch(p, '{"pose": [0,0,0,0,0,0]}')], "list"),
    ("bad key", lambda p: ["--batch", _batch(p, '[{"poses": [0,0,0,0,0,0]}]')], "item 0"),
    ("both keys", lambda p: ["--batch", _batch(
        p, '[{"pose": [0,0,0,0,0,0], "strokes": [0,0,0,0,0,0]}]')], "item 0"),
    ("batch count", lambda p: ["--batch", _batch(
        p, '[{"pose": [0,0,0,0,0,0]}, {"strokes": [0,0]}]')], "item 1"),
    ("batch strings", lambda p: ["--batch", _batch(p, '[{"pose": ["0",0,0,0,0,0]}]')], "item 0"),
    ("batch NaN", lambda p: ["--batch", _batch(p, '[{"pose": [NaN,0,0,0,0,0]}]')], "finite"),
    ("batch unreachable", lambda p: ["--batch", _batch(
        p, '[{"pose": [0,0,0,0,0,0]}, {"strokes": [10,0,0,0,0,0]}]')], "item 1"),
]


@pytest.mark.parametrize("as_json", [False, True])
@pytest.mark.parametrize("argv, message", [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES])
def test_errors(capsys, tmp_path, argv, message, as_json):
    code, out, err = _run(capsys, *argv(tmp_path), *(["--json"] if as_json else []))
    assert code == 2
    assert out == ""
    assert err.count("\n") == 1 and "error" in err and message in err


def test_unknown_preset(capsys):
    code = main(["kinematics", "--preset", "sixth-scale", "--pose", "0,0,0,0,0,0"])
    out, err = capsys.readouterr()
    assert (code, out) == (2, "")
    assert "unknown preset" in err and "fifth-scale-left" in err


@pytest.mark.parametrize("argv", [[], ["--pose", "0,0,0,0,0,0", "--strokes", "0,0,0,0,0,0"]])
def test_exactly_one_input_mode(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(["kinematics", "--preset", PRESET, *argv])
    assert exc.value.code == 2
    assert capsys.readouterr().out == ""
