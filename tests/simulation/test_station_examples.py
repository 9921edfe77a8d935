"""The shipped station documents (examples/stations/) are valid, and a shared specimen's
coupling is what an operator must see: moving one box loads the other."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from control_worker.simulation.station_specimens import make_station_specimen
from control_worker.station.config import StationConfig

EXAMPLES = sorted((Path(__file__).resolve().parents[2] / "examples" / "stations").glob("*.json"))


def test_there_are_examples():
    assert {path.stem for path in EXAMPLES} >= {"two-piers", "column-two-heights", "linked-pair"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_an_example_station_is_valid_and_its_boxes_see_each_other(path):
    station = StationConfig.load(path)
    assert len(station.ids) >= 2
    seeds = [box.worker.hardware.seed for box in station.boxes]
    assert len(set(seeds)) == len(seeds), "each box its own sensor noise"
    if not station.coupled:
        return
    specimen = make_station_specimen(station)
    loads = specimen.respond({"A": np.array([0.001, 0, 0, 0, 0, 0]), "B": np.zeros(6)})
    assert np.linalg.norm(loads["B"][:3]) > 100.0, loads        # box B feels box A's millimetre
