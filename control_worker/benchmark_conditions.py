"""The conditions a benchmark's figures claim, for ``lbcb-om bench``.

A figure "with 50 clients", "under a flood" or "over 1000 steps" is evidence
only if the clients, the flood or the steps were really there. A benchmark
measures what it achieved (clients connected, messages received, rates,
steps completed) beside the floor it needs and raises
:class:`BenchmarkConditionNotMet` when anything falls short;
``lbcb-om bench`` then prints the figures with the reason and exits 1.

Here, not in ``backend``, so that the control core's benchmarks
(:mod:`control_worker.benchmarks`) raise the same exception: the worker never
imports the backend.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping


class BenchmarkConditionNotMet(RuntimeError):
    """A benchmark's conditions did not hold (its load did not happen, its server did not answer):
    its figures are no evidence. ``figures`` holds what was measured, if anything, to print beside the reason."""

    def __init__(self, reason: str, figures: dict | None = None):
        super().__init__(reason)
        self.figures = figures or {}


def below(achieved: Mapping[str, float], floors: Mapping[str, float]) -> list[str]:
    """``"name achieved < floor"`` for each ``floors`` entry that ``achieved`` falls short of
    (a missing value, or NaN, is short too)."""
    short = []
    for name, floor in floors.items():
        value = achieved.get(name, math.nan)
        if not value >= floor:
            short.append(f"{name} {value} < {floor}")
    return short


def require(shortfalls: Iterable[str], what: str, figures: dict | None = None) -> None:
    """Raise :class:`BenchmarkConditionNotMet` (with ``figures``), ``what`` then each shortfall,
    if there are any."""
    shortfalls = [s for s in shortfalls if s]
    if shortfalls:
        raise BenchmarkConditionNotMet(f"{what}: " + "; ".join(shortfalls), figures)


def machine_load() -> dict:
    """The machine's load average (1, 5, 15 min) and CPU count, to print beside figures."""
    return {"load_average": [round(x, 2) for x in os.getloadavg()], "cpu_count": os.cpu_count()}
