"""The specimen is attached where the platform is.

Its zero is the platform's true pose when it was bolted on, not the nominal
pose: with the report's Table 4.6 length errors and a platform resting 1-2 mm
askew, a specimen attached there carries no load until the platform moves,
and the safe start (§5.4.1) then brings pressure up without moving it.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from control_worker.control.step_runner import StepRunner
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.kinematics import Kinematics
from control_worker.limits import Limits
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen

TABLE_4_6_M = (0.873e-3, -0.861e-3, 0.260e-3, 0.110e-3, 2.268e-3, 1.220e-3)
SKEW_M = (1.5e-3, -1.2e-3, 1.8e-3, -1.0e-3, 0.8e-3, 1.6e-3)
LOAD_CELL_SIGMA_N = 2.0


def _config(kind: str = "rc-pier", attached: bool = False, seed: int = 0) -> SimulatedBoxConfig:
    return SimulatedBoxConfig(initial_length_errors_m=TABLE_4_6_M, initial_strokes_m=SKEW_M,
                              specimen=SpecimenModel(kind=kind, attached=attached), seed=seed)


def _runner(box: SimulatedBox) -> StepRunner:
    geometry = preset("fifth-scale-left")
    return StepRunner(SimulatedDaq(box), Kinematics(geometry), Limits.for_geometry(geometry))


def test_the_nominal_zero_would_load_the_rc_pier():
    """Why it matters: at this skewed, mis-built pose the pier's nominal zero is
    several kN away, so a specimen zeroed there could not be balanced."""
    box = SimulatedBox(_config())
    loads = make_specimen("rc-pier").peek(box.pose)
    assert np.abs(loads[:3]).max() > 5e3


def test_a_specimen_attached_at_a_skewed_pose_carries_no_load():
    box = SimulatedBox(_config())
    runner = _runner(box)
    runner.hold(50)                                   # pressure off, detached: time passes
    event = box.attach_specimen()
    runner.hold(50)
    readings = np.array([box.read_forces() for _ in range(20)])
    assert np.abs(readings).max() < 5 * LOAD_CELL_SIGMA_N
    assert np.abs(box.loads).max() < 1e-6
    assert event.time_s == pytest.approx(0.05)


def test_a_specimen_attached_at_start_up_is_zeroed_at_the_rest_pose():
    box = SimulatedBox(_config(attached=True))
    assert np.abs(box.read_forces()).max() < 5 * LOAD_CELL_SIGMA_N
    [event] = box.attach_events
    assert event.time_s == 0.0
    np.testing.assert_allclose(event.pose, box.pose, atol=1e-15)


def test_the_attach_event_records_time_and_pose():
    box = SimulatedBox(_config())
    assert box.attach_events == [] and not box.specimen_attached
    box.advance(0.25)
    pose = box.pose.copy()
    event = box.attach_specimen()
    assert box.specimen_attached and box.attach_events == [event]
    assert event.time_s == 0.25
    np.testing.assert_array_equal(event.pose, pose)
    document = event.to_dict()
    assert document == {"event": "attach", "time_s": 0.25, "pose": list(pose)}


def test_the_reaction_is_a_function_of_the_pose_relative_to_the_attach_pose():
    box = SimulatedBox(_config(kind="linear-beam-column"))
    box.attach_specimen()
    runner = _runner(box)
    runner.auto_balance()
    for state in (Pressure.LOW, Pressure.HIGH):
        runner.set_pressure(state)
        runner.hold(300)
    runner.run_step(runner.target_pose + np.array([1e-3, 0, 0, 0, 0, 0]))
    stiffness = make_specimen("linear-beam-column").elastic_stiffness()
    relative = box.pose - np.array(box.attach_events[0].pose)
    np.testing.assert_allclose(box.loads, stiffness @ relative, rtol=1e-9, atol=1e-9)
    assert box.loads[0] > 2e3                         # ~1 mm of x on 2.97 kN/mm


def test_a_detached_specimen_carries_nothing_while_the_platform_moves():
    box = SimulatedBox(_config())
    runner = _runner(box)
    runner.auto_balance()
    runner.set_pressure(Pressure.HIGH)
    runner.hold(200)
    runner.run_step(runner.target_pose + np.array([1e-3, 0, 0, 0, 0, 0]))
    assert np.abs(box.loads).max() == 0.0
    assert np.abs(box.read_forces()).max() < 5 * LOAD_CELL_SIGMA_N


def test_attaching_twice_is_refused_and_changes_nothing():
    box = SimulatedBox(_config(attached=True))
    before = list(box.attach_events)
    box.advance(0.1)
    with pytest.raises(RuntimeError, match="already attached"):
        box.attach_specimen()
    assert box.attach_events == before


def test_attached_must_be_a_boolean():
    with pytest.raises(ValidationError, match="attached"):
        SpecimenModel(kind="rc-pier", attached="sometimes")


def _pressurise_and_watch(runner: StepRunner) -> tuple[float, float]:
    """Largest translation of the true platform (m) and largest actuator-force
    change (N) while pressure comes up, low then high."""
    box = runner.daq.box
    pose, forces = box.pose.copy(), np.array(box.forces)
    motion = force_change = 0.0
    for state in (Pressure.LOW, Pressure.HIGH):
        runner.set_pressure(state)
        for _ in range(500):
            runner.hold(1)
            motion = max(motion, float(np.abs(box.pose[:3] - pose[:3]).max()))
            force_change = max(force_change, float(np.abs(np.array(box.forces) - forces).max()))
    return motion, force_change


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_auto_balance_with_the_rc_pier_attached_does_not_move_the_platform(seed):
    box = SimulatedBox(_config(seed=seed))
    runner = _runner(box)
    runner.hold(20)
    box.attach_specimen()
    runner.auto_balance()
    motion, force_change = _pressurise_and_watch(runner)
    assert motion < 0.05e-3
    assert force_change < 1e3
