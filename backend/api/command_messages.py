"""What an audited command did, in one line for the archive: the values that matter, in lab units.

Commands travel in SI (m, rad, N, N·m); the line says them as the lab reads them
(mm, deg, kN, kN·m; :data:`LAB_UNITS`), e.g. ``"admin: pressure → high"``,
``"admin: step x → 12.000 mm (+2.000), others stay"``. The event's data keeps the
full parameters; this is only the message.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES

# Lab units of the six DOFs and six loads: (unit, per SI unit).
_LENGTH, _ANGLE, _FORCE, _MOMENT = ("mm", 1e3), ("deg", 180 / math.pi), ("kN", 1e-3), ("kN·m", 1e-3)
POSE_UNITS = (_LENGTH,) * 3 + (_ANGLE,) * 3
LOAD_UNITS = (_FORCE,) * 3 + (_MOMENT,) * 3
ACTUATOR_UNIT = _LENGTH
LAB_UNITS = {"length": "mm", "angle": "deg", "force": "kN", "moment": "kN·m"}
# A DOF "moves" when its target changes by more than this, SI: the default servo
# tolerance (0.02 mm) for x, y, z, 0.1 mrad (0.006 deg) for the rotations. A form's
# untouched fields hold the measured pose, microns off the target in use. A step smaller
# than that in every DOF names the DOFs that change at all.
MOVE_EPSILON = (2e-5,) * 3 + (1e-4,) * 3
CHANGE_EPSILON = (1e-9,) * 6
MAX_ROWS_LISTED = 3        # a playlist's rows named in the line; the rest counted


def _number(value) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def _lab(value, unit: tuple[str, float], signed: bool = False) -> str:
    number = _number(value)
    if number is None:
        return "?"
    return f"{number * unit[1]:{'+' if signed else ''}.3f} {unit[0]}"


def _six(value) -> list[float | None] | None:
    if not isinstance(value, list | tuple) or len(value) != 6:
        return None
    return [_number(v) for v in value]


def describe_target(target, load_axes: Sequence[str] = (), before=None) -> str:
    """A pose target (loads on ``load_axes``) as ``"x → 12.000 mm (+2.000), z → 0.000 mm"``:
    the DOFs that move from ``before`` (the target in use, SI), or every DOF without it;
    a load-controlled DOF as its load target."""
    values, previous = _six(target), _six(before)
    if values is None:
        return "target ?"
    parts = _target_parts(values, load_axes, previous, MOVE_EPSILON) or _target_parts(
        values, load_axes, previous, CHANGE_EPSILON)
    if not parts:
        return "no DOF moves"
    return ", ".join(parts) + (", others stay" if previous is not None and len(parts) < 6 else "")


def _target_parts(values, load_axes, previous, epsilon: tuple[float, ...]) -> list[str]:
    parts = []
    for i, name in enumerate(DOF_NAMES):
        if name in load_axes:
            parts.append(f"{'F' if i < 3 else 'M'}{name[-1]} → {_lab(values[i], LOAD_UNITS[i])} (load)")
            continue
        old = previous[i] if previous is not None else None
        if old is not None and values[i] is not None:
            delta = values[i] - old
            if abs(delta) > epsilon[i]:
                parts.append(f"{name} → {_lab(values[i], POSE_UNITS[i])} ({delta * POSE_UNITS[i][1]:+.3f})")
        else:
            parts.append(f"{name} → {_lab(values[i], POSE_UNITS[i])}")
    return parts


def _function(params: dict) -> str:
    space = params.get("space", "cartesian")
    amplitude = _six(params.get("amplitude")) or []
    units = POSE_UNITS if space == "cartesian" else (ACTUATOR_UNIT,) * 6
    names = DOF_NAMES if space == "cartesian" else ACTUATOR_NAMES
    moving = [f"{names[i]} ±{_lab(a, units[i])}" for i, a in enumerate(amplitude) if a]
    shape = params.get("shape", "sine")
    frequency = _number(params.get("frequency_hz"))
    rate = f"{frequency:g} Hz" if frequency is not None else "? Hz"
    if shape == "sweep" and _number(params.get("end_frequency_hz")) is not None:
        rate += f" → {params['end_frequency_hz']:g} Hz"
    cycles = _number(params.get("cycles", 1.0))
    count = f"{cycles:g}" if cycles is not None else "?"
    return f"{shape} ({space}) {', '.join(moving) or 'no amplitude'} at {rate}, {count} cycles"


def _row(values, load_axes, previous) -> str:
    """A playlist row: its load targets, and the DOFs whose target differs from the row
    before (from zero for the first), without increments."""
    if values is None:
        return "target ?"
    parts = []
    for i, name in enumerate(DOF_NAMES):
        if name in load_axes:
            parts.append(f"{'F' if i < 3 else 'M'}{name[-1]} → {_lab(values[i], LOAD_UNITS[i])} (load)")
        elif values[i] is None or previous[i] is None or abs(values[i] - previous[i]) > MOVE_EPSILON[i]:
            parts.append(f"{name} → {_lab(values[i], POSE_UNITS[i])}")
    return ", ".join(parts) or "no change"


def _playlist(params: dict) -> str:
    if isinstance(params.get("file"), str):
        return f"file {params['file']}"
    rows = params.get("targets")
    if not isinstance(rows, list):
        return "?"
    listed, previous = [], [0.0] * 6
    for row in rows[:MAX_ROWS_LISTED]:
        row = row if isinstance(row, dict) else {"target": row}
        values = _six(row.get("target"))
        listed.append("(" + _row(values, row.get("load_axes") or (), previous) + ")")
        previous = values or previous
    more = f" … {len(rows) - MAX_ROWS_LISTED} more" if len(rows) > MAX_ROWS_LISTED else ""
    return f"{len(rows)} row{'s' if len(rows) != 1 else ''}: " + "; ".join(listed) + more


def describe(method: str, params: dict, before=None) -> str:
    """The values that matter of ``method`` with ``params`` (SI), lab units; "" for none.

    ``before``: the Cartesian target in use before a step or move (SI), to say which
    DOFs move."""
    params = params if isinstance(params, dict) else {}
    if method == "pressure":
        return f"→ {params.get('state', '?')}"
    if method == "step":
        return describe_target(params.get("target"), params.get("load_axes") or (), before)
    if method == "move":
        return describe_target(params.get("pose"), (), before)
    if method == "jog":
        return f"{params.get('actuator', '?')} {_lab(params.get('delta_m'), ACTUATOR_UNIT, signed=True)}"
    if method == "function":
        return _function(params)
    if method == "playlist":
        return _playlist(params)
    if method == "calibrate":
        return f"{params.get('method', 'lengths')} calibration, instrument {params.get('instrument', 'simulated')}"
    if method == "calibration_import":
        text = params.get("csv")
        rows = len([line for line in text.splitlines() if line.strip()]) if isinstance(text, str) else 0
        return f"{rows} lines of instrument readings"
    return ""
