"""Actuator colours: how much of its stroke or its rated force each actuator uses.

Usage is |stroke| / half stroke or |force| / rated force, per actuator (0 at
rest, 1 at the rating). The colour runs green → amber → red: amber at
:data:`AMBER_AT`, red from :data:`RED_AT` on (the presets' default limit bands
sit at 95 % of the strokes and 90 % of the rated forces, so red is "near a trip").
Colours are quantised to :data:`LEVELS` steps, so a noisy reading does not resend
a colour every update.
"""

from __future__ import annotations

import numpy as np

from control_worker.geometry import Geometry

MODES = ("stroke", "force")
AMBER_AT = 0.5
RED_AT = 0.9
LEVELS = 20
_GREEN, _AMBER, _RED = np.array((46, 160, 67)), np.array((230, 160, 20)), np.array((210, 40, 40))


def usage(mode: str, geometry: Geometry, strokes_m, forces_n) -> np.ndarray:
    """Per-actuator usage, shape (6,): |stroke|/half stroke (``"stroke"``) or |force|/rating (``"force"``).

    Raises
    ------
    ValueError
        ``mode`` is not one of :data:`MODES`.
    """
    if mode == "stroke":
        return np.abs(np.asarray(strokes_m, dtype=float)) / geometry.stroke_limit_m
    if mode == "force":
        return np.abs(np.asarray(forces_n, dtype=float)) / geometry.force_capacity_n
    raise ValueError(f"colour mode must be one of {MODES}, not {mode!r}")


def usage_colour(fraction: float) -> tuple[int, int, int]:
    """RGB (0-255) for a usage fraction; NaN (a reading that is not a number) is red."""
    if not np.isfinite(fraction):
        return tuple(int(c) for c in _RED)
    level = min(max(fraction, 0.0), RED_AT)
    level = round(level / RED_AT * LEVELS) / LEVELS * RED_AT           # quantised
    if level <= AMBER_AT:
        rgb = _GREEN + (_AMBER - _GREEN) * (level / AMBER_AT)
    else:
        rgb = _AMBER + (_RED - _AMBER) * ((level - AMBER_AT) / (RED_AT - AMBER_AT))
    return tuple(int(round(c)) for c in rgb)
