"""``lbcb-om kinematics``: pose <-> actuator lengths and strokes of a preset box.

SI units in and in ``--json`` out (m, rad); the table shows mm and degrees.
``--pose`` runs Eq. (4.9); ``--strokes`` runs the Newton-Raphson forward
solution (App. A) from a cold start at zero; ``--batch FILE`` takes a JSON list
of ``{"pose": [...]}`` / ``{"strokes": [...]}`` objects, each stroke set
warm-started from the previous solution. Negative values need the ``=`` form:
``--pose=-0.01,0,0,0,0,0``.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, PRESETS, preset
from control_worker.kinematics import Kinematics

_MM, _DEG = 1e3, 180.0 / math.pi
_COL = 11  # width of one numeric column in the tables


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "kinematics", help="convert between a pose and actuator strokes",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", required=True, metavar="NAME",
                        help=f"box geometry: {', '.join(PRESETS)}")
    parser.add_argument("--control-point", default="0,0,0", metavar="X,Y,Z",
                        help="control point relative to the platform centre, m (default 0,0,0)")
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--pose", metavar="X,Y,Z,RX,RY,RZ", help="pose, m and rad")
    what.add_argument("--strokes", metavar="S1,...,S6", help="strokes X1,X2,Y1,Z1,Z2,Z3, m")
    what.add_argument("--batch", metavar="FILE", help="JSON list of {pose|strokes} objects")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.set_defaults(run=run)


def _numbers(value, count: int, what: str) -> np.ndarray:
    """``value`` (comma-separated text or a JSON list) -> ``count`` finite floats."""
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, list) or len(items) != count:
        got = len(items) if isinstance(items, list) else type(items).__name__
        raise ValueError(f"{what}: expected {count} numbers, got {got}")
    try:
        if not isinstance(value, str) and not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
            raise TypeError  # JSON: numbers only, not "1.0", true or null
        out = np.array([float(v) for v in items])
    except (TypeError, ValueError):
        raise ValueError(f"{what}: not all numbers: {value!r}") from None
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{what}: values must be finite, got {value!r}")
    return out


def _requests(args) -> tuple[list[tuple[str, np.ndarray]], bool]:
    """[(kind, vector), ...] from the command line, and whether it is a batch."""
    if args.pose is not None:
        return [("pose", _numbers(args.pose, 6, "--pose"))], False
    if args.strokes is not None:
        return [("strokes", _numbers(args.strokes, 6, "--strokes"))], False
    try:
        with open(args.batch, encoding="utf-8") as fh:
            items = json.load(fh)
    except OSError as exc:
        raise ValueError(f"--batch: cannot read {args.batch!r}: {exc.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--batch: {args.batch!r} is not valid JSON: {exc}") from None
    if not isinstance(items, list):
        raise ValueError("--batch: the file must hold a JSON list of objects")
    out = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or len(item) != 1 or not set(item) <= {"pose", "strokes"}:
            raise ValueError(f"--batch item {i}: expected {{\"pose\": [...]}} or "
                             f"{{\"strokes\": [...]}}, got {json.dumps(item)[:80]}")
        kind, vector = next(iter(item.items()))
        out.append((kind, _numbers(vector, 6, f"--batch item {i} {kind}")))
    return out, True


def _solve(kin: Kinematics, kind: str, vector: np.ndarray, label: str) -> dict:
    if kind == "pose":
        pose, strokes = vector, kin.inverse(vector)
    else:
        try:
            pose, strokes = kin.forward(vector), vector
        except RuntimeError as exc:  # KinematicsError
            raise type(exc)(f"{label}{exc}") from None
    limit = kin.geometry.stroke_limit_m
    return {"pose": [float(v) for v in pose],
            "lengths": [float(v) for v in strokes + kin.l0],
            "strokes": [float(v) for v in strokes],
            "within_stroke_limits": bool(np.all(np.abs(strokes) <= limit))}


def _pose_cells(pose) -> list[str]:
    return [f"{v * (_MM if k < 3 else _DEG):{_COL}.{3 if k < 3 else 4}f}"
            for k, v in enumerate(pose)]


def _pose_headers() -> list[str]:
    return [f"{n + (' [mm]' if k < 3 else ' [deg]'):>{_COL}}" for k, n in enumerate(DOF_NAMES)]


def _table_one(result: dict, limit_m: np.ndarray) -> str:
    lines = ["pose (control point)", " ".join(_pose_headers()), " ".join(_pose_cells(result["pose"])),
             "", f"{'actuator':<8} " + " ".join(f"{h:>{_COL + 3}}" for h in
                                                  ("length [mm]", "stroke [mm]", "limit [mm]"))]
    for name, length, stroke, limit in zip(ACTUATOR_NAMES, result["lengths"],
                                           result["strokes"], limit_m):
        lines.append(f"{name:<8} " + " ".join(f"{v * _MM:{_COL + 3}.3f}"
                                              for v in (length, stroke, limit)))
    ok = "yes" if result["within_stroke_limits"] else "NO"
    lines += ["", f"within stroke limits: {ok}"]
    return "\n".join(lines)


def _table_many(results: list[dict]) -> str:
    head = ([f"{'#':>4}"] + _pose_headers()
            + [f"{n + ' [mm]':>{_COL}}" for n in ACTUATOR_NAMES] + [" within limits"])
    lines = [" ".join(head)]
    for i, r in enumerate(results):
        cells = [f"{i:>4}"] + _pose_cells(r["pose"]) + [f"{s * _MM:{_COL}.3f}" for s in r["strokes"]]
        cells.append(f"{'yes' if r['within_stroke_limits'] else 'NO':>14}")
        lines.append(" ".join(cells))
    return "\n".join(lines) + "\n(strokes shown; --json also gives lengths)"


def run(args) -> int:
    geometry = preset(args.preset)
    kin = Kinematics(geometry, _numbers(args.control_point, 3, "--control-point"))
    requests, batch = _requests(args)
    # Solve everything before printing: an error leaves stdout empty.
    results = [_solve(kin, kind, vector, f"--batch item {i}: " if batch else "")
               for i, (kind, vector) in enumerate(requests)]
    if args.json:
        print(json.dumps(results if batch else results[0], allow_nan=False))
    elif batch:
        print(_table_many(results))
    else:
        print(_table_one(results[0], geometry.stroke_limit_m))
    return 0
