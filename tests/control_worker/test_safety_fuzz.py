"""The stateful safety fuzzer (``safety_fuzzer.py``): seeded sequences of commands
from two clients with no delay between them, worker kills and restarts, sensor
faults, stalls and a yielding specimen, the invariants checked at every plant step.

``make test`` runs one seeded run of ``LBCB_OM_FUZZ_COMMANDS`` commands (default
10,000; seed ``LBCB_OM_FUZZ_SEEDS``, default 0); ``make fuzz`` runs as many on each
of several seeds.
A violation is shrunk to a short sequence, printed in the failure.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
import safety_fuzzer

pytestmark = pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs POSIX /dev/shm")

COMMANDS = int(os.environ.get("LBCB_OM_FUZZ_COMMANDS", "10000"))
SEEDS = [int(s) for s in os.environ.get("LBCB_OM_FUZZ_SEEDS", "0").split(",")]


@pytest.mark.parametrize("seed", SEEDS)
def test_no_command_sequence_breaks_a_safety_invariant(tmp_path, seed, caplog):
    caplog.set_level(logging.ERROR)         # the worker logs every refusal and hold: thousands
    sequence = safety_fuzzer.generate(seed, COMMANDS)
    try:
        rig = safety_fuzzer.run(sequence, tmp_path / "run")
    except safety_fuzzer.Violation as violation:
        shortest = safety_fuzzer.shrink(violation.sequence, tmp_path, violation.invariant, budget=60)
        lines = "\n".join(f"  {step}" for step in shortest)
        pytest.fail(f"seed {seed}: {violation}\nshortest sequence ({len(shortest)} commands):\n{lines}")
    # the run exercised the box, not only refusals
    accepted = {name: n for name, n in rig.stats.items() if name.endswith("accepted")}
    assert accepted.get("step accepted", 0) + accepted.get("move accepted", 0) >= 5, rig.stats
    assert accepted.get("fault_reset accepted", 0) > 0 and accepted.get("pressure accepted", 0) > 0, rig.stats
    assert rig.starts >= 1 + sum(1 for _c, method, _p, _t in sequence if method == "kill")


def test_the_fuzzer_sees_a_pressure_rise_after_an_estop(tmp_path, monkeypatch):
    """The fuzzer can fail: with the authority's pressure check taken out and the plant
    applying a tick's e-stop before its pressure request (both layers of the protection
    removed), the e-stop then pressure-high sequence breaks invariant 1."""
    from control_worker.hardware.daq import Pressure
    from control_worker.simulation.plant_process import Plant
    from control_worker.worker.safety import SafetyAuthority

    monkeypatch.setattr(SafetyAuthority, "check_pressure", lambda self, state, runner=None: self.estops)
    monkeypatch.setattr(SafetyAuthority, "confirm_pressure", lambda self, state, before: None)
    step = Plant.step

    def estop_first(plant):
        if plant.values[17] != plant._estops:
            plant._estops = plant.values[17]
            plant.box.set_pressure(Pressure.OFF)
        step(plant)

    monkeypatch.setattr(Plant, "step", estop_first)
    sequence = [(0, "auto_balance", {}, 400), (0, "pressure", {"state": "low"}, 5),
                (0, "pressure", {"state": "high"}, 5), (0, "estop", {}, 0), (1, "pressure", {"state": "low"}, 20)]
    with pytest.raises(safety_fuzzer.Violation) as found:
        safety_fuzzer.run(sequence, tmp_path)
    assert found.value.invariant == "1"
