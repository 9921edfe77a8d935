"""The controller against a plant that does not share its kinematics.

Elsewhere the simulated box follows its true lengths with the controller's own
``Kinematics`` class, so an error in it moves the controller and the plant
alike and no integration test can see it. Here the platform follows its legs
with ``tests/independent_kinematics.py`` (the pins alone, scipy's rotation, a
plain Newton on the six distances, the statics of the leg forces): the control
point the box really reached is compared with the target.

The bound on the reached pose is the stroke tolerances (0.02 mm on X1, X2,
0.01 mm on the others) mapped to Cartesian at the zero pose by the independent
model; the steps reach 20 mm and 1.5°, and end within 0.47 of it. Z1's platform
pin 1 mm off in x in the controller's kinematics only leaves the first step
(8 mm in x) 14 µm off in z and 0.09 mrad in θy, beyond that bound (10 µm,
0.068 mrad); with the controller's own kinematics as the plant the same error
passes ``tests/control_worker/test_ramp_hold.py`` unseen.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from independent_kinematics import IndependentKinematics, IndependentPlantKinematics

from control_worker.control.ramp_hold import DEFAULT_TOLERANCE_M, RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.kinematics import Kinematics
from control_worker.limits import Limits
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

SETTINGS = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2)
SETTLE_TICKS = 300
DEG = math.radians(1.0)
# Within the presets' limits: < 10 mm and 2° per step, ≤ 25.4 mm and 5° from zero.
TARGETS = [
    (8e-3, 0.0, 0.0, 0.0, 0.0, 0.0),
    (16e-3, 0.0, 0.0, 0.0, 0.0, 0.0),
    (20e-3, 6e-3, 6e-3, 0.0, 0.0, 0.0),
    (18e-3, 8e-3, 6e-3, DEG, DEG, DEG),
    (12e-3, 4e-3, 2e-3, 1.5 * DEG, -0.5 * DEG, -0.5 * DEG),
    (6e-3, 0.0, 0.0, 0.0, 0.0, 0.0),
]
TOLERANCE_M = np.array(DEFAULT_TOLERANCE_M)


def _start(specimen: str) -> tuple[StepRunner, SimulatedBox]:
    """The 1/5th-scale box with the independent plant, its controller on the nominal
    geometry, auto-balanced and at high pressure."""
    config = SimulatedBoxConfig(specimen=SpecimenModel(kind=specimen))
    box = SimulatedBox(config, plant_kinematics=IndependentPlantKinematics)
    geometry = preset(config.preset)
    runner = StepRunner(SimulatedDaq(box), Kinematics(geometry, config.attachment_point_m),
                        Limits.for_geometry(geometry), SETTINGS)
    runner.auto_balance()
    for state in (Pressure.LOW, Pressure.HIGH):
        runner.set_pressure(state)
        runner.hold(SETTLE_TICKS)
    return runner, box


def _reach_bound(control_point_m) -> np.ndarray:
    """How far the true control point may be from the target when every stroke is within
    its tolerance: Σ_j |∂u/∂l_j|·tol_j per DOF (m, rad), from the independent model."""
    model = IndependentKinematics(preset("fifth-scale-left"), control_point_m)
    return np.abs(np.linalg.inv(model.jacobian(np.zeros(6)))) @ TOLERANCE_M


@pytest.fixture(scope="module")
def empty_box_steps():
    runner, box = _start("none")
    reached = []
    for target in TARGETS:
        result = runner.run_step(target)
        assert result.converged, result.step
        reached.append((np.array(target), box.pose.copy(), result))
    assert not runner.limits.events
    return reached, SimulatedBoxConfig().attachment_point_m


def test_the_plant_is_not_the_controllers_kinematics():
    box = SimulatedBox(SimulatedBoxConfig(specimen=SpecimenModel(kind="none")),
                       plant_kinematics=IndependentPlantKinematics)
    assert type(box._plant) is IndependentPlantKinematics
    assert not isinstance(box._plant, Kinematics)


def test_the_true_control_point_reaches_each_target(empty_box_steps):
    reached, control_point = empty_box_steps
    bound = _reach_bound(control_point)
    for target, truth, result in reached:
        # The plant's own pose, not the controller's reading of its LVDTs.
        assert np.all(np.abs(truth - target) <= bound), (result.step, (truth - target).tolist(), bound.tolist())


def test_the_controllers_measured_pose_agrees_with_the_plant(empty_box_steps):
    reached, control_point = empty_box_steps
    bound = _reach_bound(control_point)
    for _, truth, result in reached:
        # Hold-averaged pose from the noisy LVDTs (σ 1.5 µm) vs the plant's at the end of hold.
        # Seen at up to 0.06 of the bound; the 1 mm pin error makes it 1.5 in θy.
        assert np.all(np.abs(result.measured - truth) <= 0.2 * bound), result.step


def test_loads_on_the_column_follow_the_plants_statics():
    """The welded column, loaded by a lateral step: the controller's loads (its J_k over
    the load cells) agree with the specimen's answer to the plant's true pose."""
    runner, box = _start("linear-beam-column")
    result = runner.run_step([1e-3, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert result.converged
    truth = box.specimen.respond(box.pose - np.array(box.attach_events[-1].pose))
    assert abs(truth[0]) > 1000.0                              # it carries a real load
    # Load-cell noise and the piston inertia/friction in the rod forces: within 2 % of Fx.
    assert abs(result.loads[0] - truth[0]) <= 0.02 * abs(truth[0])
