"""The station's safety fuzzer (``station_fuzzer.py``): seeded sequences of commands and faults
on two boxes of one station, every box's invariants and the station's hold checked at every tick
from the plants. ``LBCB_OM_STATION_FUZZ_COMMANDS`` (default 2,000) commands on each seed of
``LBCB_OM_FUZZ_SEEDS`` (default 0)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import station_fuzzer

from control_worker.worker import safety

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

COMMANDS = int(os.environ.get("LBCB_OM_STATION_FUZZ_COMMANDS", "2000"))
SEEDS = [int(s) for s in os.environ.get("LBCB_OM_FUZZ_SEEDS", "0").split(",")]


@pytest.mark.parametrize("seed", SEEDS)
def test_no_command_sequence_on_a_station_breaks_a_safety_invariant(tmp_path, seed, caplog):
    caplog.set_level(logging.ERROR)
    sequence = station_fuzzer.generate(seed, COMMANDS)
    try:
        station = station_fuzzer.run(sequence, tmp_path / "run")
    except station_fuzzer.Violation as violation:
        pytest.fail(f"seed {seed}: {violation}\nlast commands:\n"
                    + "\n".join(f"  {step}" for step in violation.sequence[-15:]))
    assert station.raises >= 3, "the run raised the station's hold word too rarely to test it"
    for box, rig in station.rigs.items():
        accepted = {name: n for name, n in rig.stats.items() if name.endswith("accepted")}
        assert accepted.get("step accepted", 0) + accepted.get("move accepted", 0) >= 3, (box, rig.stats)


def test_the_station_fuzzer_sees_a_box_that_ignores_the_hold_word(tmp_path, monkeypatch):
    """The fuzzer can fail: with the other boxes' raises ignored, box B moves on after A's e-stop."""
    monkeypatch.setattr(safety.SafetyAuthority, "station_hold", lambda self, *args: "")
    sequence = [("A", 0, "fault_reset", {}, 0), ("B", 0, "fault_reset", {}, 0),
                ("A", 0, "auto_balance", {}, 0), ("B", 0, "auto_balance", {}, 300),
                ("A", 0, "pressure", {"state": "low"}, 0), ("A", 0, "pressure", {"state": "high"}, 0),
                ("B", 0, "pressure", {"state": "low"}, 0), ("B", 0, "pressure", {"state": "high"}, 5),
                ("A", 0, "estop", {}, 5),
                ("B", 0, "step", {"target": [0.004, 0, 0, 0, 0, 0]}, 400)]
    with pytest.raises(station_fuzzer.Violation) as caught:
        station_fuzzer.run(sequence, tmp_path / "run")
    assert caught.value.invariant in ("3", "6")
