"""Load control on a yielding specimen: the step ends, the box holds (beyond report §5.3).

The RC pier (Table B.1: 7.52 kN/mm, 3.4 kN strength, 1.2 mm yield drift) is
asked for Fx = 4.5 kN with x in load control and every other axis held at 0.
Before the safeguards the iterative ramps of Eq. 5.14 pushed x from 0 to
11.6 mm in 11 iterations (Broyden's K_xx clipped at 0.02 of the elastic one,
each Δũ capped at 1 mm) while Fx stayed at 3.4-3.55 kN, until the Z1 force
limit tripped. Each of the three safeguards (the displacement budget, the
collapsed tangent stiffness, the load not approaching its target) is shown
stopping that step on its own, the other two switched off by their settings;
the defaults stop it at 2 mm. Then the same rules number by number on plants
of known stiffness, and a load target beyond the load band refused before
anything moves.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from pydantic import ValidationError

from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import (LoadNotApproaching, LoadRunaway, MixedModeController,
                                               MixedModeSettings, SpecimenYielding)
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult
from control_worker.geometry import preset
from control_worker.limit_settings import LimitSettings
from control_worker.limits import LimitKind, LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen
from control_worker.worker.config import WorkerConfig
from control_worker.worker.errors import CommandError
from worker_harness import run_ticks, virtual_worker

PRESET = "fifth-scale-left"
PUSH = [4500.0, 0.0, 0.0, 0.0, 0.0, 0.0]        # Fx beyond the pier's 3.4 kN strength
X_LOAD = {"x"}

# Each safeguard off, by its settings: a budget as large as the settings allow,
# more ramps in a row than a step may take.
NO_BUDGET = {"displacement_budget_factor": 100.0, "max_step_displacement": (0.25,) * 3 + (0.5,) * 3}
NO_TANGENT = {"yield_iterations": 200}
NO_STAGNATION = {"stagnation_iterations": 200}


def _pier(**settings):
    """The RC pier on the simulated box with the preset's tight limits, and a controller
    from the pier's elastic stiffness."""
    runner = start_box(SimulatedBoxConfig(specimen=SpecimenModel(kind="rc-pier")), RampHoldSettings())
    runner.limits = LimitSettings.for_preset(PRESET).build(preset(PRESET))
    controller = MixedModeController(runner, make_specimen("rc-pier").elastic_stiffness(),
                                     MixedModeSettings(**settings))
    return runner, controller


def _true_x(runner) -> float:
    """The platform's true x displacement from where the pier was attached (m)."""
    box = runner.daq.box
    return float((box.pose - np.array(box.attach_events[-1].pose))[0])


def _pistons(runner) -> np.ndarray:
    return np.array(runner.daq.box.actuators.piston_strokes)


# ---- the reproduction ----------------------------------------------------------------------
def test_a_load_beyond_the_strength_stops_near_yield_and_the_box_holds():
    runner, controller = _pier()
    start = controller.command[0]
    with pytest.raises(StepFault) as fault:
        controller.run_step(PUSH, X_LOAD)
    x = _true_x(runner)
    assert x < 5e-3, f"x ran to {x * 1e3:.2f} mm: {fault.value}"
    assert x == pytest.approx(2.0e-3, abs=0.05e-3)           # the 2 mm budget (2 × max_increment)
    assert isinstance(fault.value, SpecimenYielding)
    message = str(fault.value)
    print(f"\n{message}")
    assert message.startswith("the specimen is yielding in x: ") and message.endswith("; holding")
    assert "Fx 3.3" in message or "Fx 3.4" in message
    assert not runner.limits.latched                          # stopped by the controller, no trip
    # Held at the last command sent: the pistons stay where the last ramp left them.
    assert controller.command[0] - start == pytest.approx(2.0e-3, rel=1e-9)
    assert controller.step_count == 0
    before = _pistons(runner)
    runner.hold(300)
    assert np.max(np.abs(_pistons(runner) - before)) < 20e-6
    assert not runner.limits.latched


@pytest.mark.parametrize("kept, off, message, reached_mm", [
    ("budget", {**NO_TANGENT, **NO_STAGNATION},
     r"^the specimen is yielding in x: Fx 3\.\d\d kN after 2\.00 mm \(budget 2\.00 mm\); holding$", 2.0),
    ("tangent", {**NO_BUDGET, **NO_STAGNATION},
     r"^the specimen is yielding in x: tangent stiffness -?\d % of the initial one; Fx 3\.\d\d kN "
     r"after 2\.6\d mm; holding$", 2.63),
    ("stagnation", {**NO_BUDGET, **NO_TANGENT},
     r"^the load is not approaching its target in x: Fx 3\.\d\d kN against 4\.50 kN, 22\.\d tolerances "
     r"off after 4 iterations \(23\.\d 3 iterations before\); holding$", 3.63),
])
def test_each_safeguard_alone_stops_the_runaway(kept, off, message, reached_mm):
    # Without the one kept, the step runs on to the Z1 force limit at 11.6 mm of x.
    runner, controller = _pier(**off)
    with pytest.raises(LoadRunaway, match=message) as fault:
        controller.run_step(PUSH, X_LOAD)
    expected = LoadNotApproaching if kept == "stagnation" else SpecimenYielding
    assert type(fault.value) is expected
    assert _true_x(runner) == pytest.approx(reached_mm * 1e-3, abs=0.05e-3)
    assert not runner.limits.latched


def test_loads_up_to_the_strength_are_still_reached():
    # No false alarm below the strength: 3.0 kN at ~1.0 mm, 3.4 kN at ~1.2 mm, each in three
    # iterative ramps (through the cracked branch, secant ~30 % of the elastic K_xx).
    runner, controller = _pier(load_tolerance=(50.0,) * 3 + (5.0,) * 3)
    for fx in (3000.0, 3400.0):
        result = controller.run_step([fx, 0, 0, 0, 0, 0], X_LOAD)
        assert abs(result.loads[0] - fx) <= 50.0
        assert abs(runner.daq.box.loads[0] - fx) <= 60.0
    assert _true_x(runner) < 1.5e-3


# ---- the rules on plants of known stiffness -----------------------------------------------------
K0 = np.diag([1e6, 2e6, 4e6, 1e4, 2e4, 4e4])          # N/m, N·m/rad
Z_LOAD = {"z"}


def _result(pose, loads) -> StepResult:
    zeros = np.zeros(6)
    return StepResult(step=0, target=np.array(pose, float), target_strokes=zeros,
                      measured=np.array(pose, float), loads=np.array(loads, float), strokes=zeros,
                      forces=zeros, commands=zeros, iterations=0, converged=True,
                      convergence_time_s=0.0, duration_s=0.0)


class LinearPlant:
    """Reaches every command exactly; answers f = K·u."""

    def __init__(self, stiffness):
        self.stiffness = np.array(stiffness, float)
        self.commands: list[np.ndarray] = []

    def __call__(self, command, settings) -> StepResult:
        self.commands.append(np.array(command, float))
        return _result(command, self.stiffness @ command)


class SeizedPlant(LinearPlant):
    """The control point never leaves where it started (a seized piston, a slipping grip):
    the commands go out, the pose and the loads stay."""

    def __call__(self, command, settings) -> StepResult:
        self.commands.append(np.array(command, float))
        return _result(np.zeros(6), np.zeros(6))


def _controller(settings: MixedModeSettings | None = None) -> MixedModeController:
    return MixedModeController(SimpleNamespace(target_pose=np.zeros(6)), K0, settings)


def _drive(controller, target, modes, plant):
    procedure = controller.procedure(target, modes)
    request = next(procedure)
    while True:
        try:
            request = procedure.send(plant(*request))
        except StopIteration as done:
            return done.value


def test_the_budget_is_the_factor_times_the_predicted_move():
    # 4 kN on K_zz = 4 MN/m predicts 1 mm; the specimen is 5 times softer and needs 5 mm.
    # The command goes to 3 mm (3 × 1 mm), no further, and the step ends there.
    plant = LinearPlant(0.2 * K0)
    controller = _controller()
    with pytest.raises(SpecimenYielding,
                       match=r"^the specimen is yielding in z: Fz 2\.40 kN after 3\.00 mm "
                             r"\(budget 3\.00 mm\); holding$"):
        _drive(controller, [0, 0, 4000.0, 0, 0, 0], Z_LOAD, plant)
    z = [c[2] for c in plant.commands]
    assert max(z) == pytest.approx(3e-3, rel=1e-9) and z[-1] == pytest.approx(3e-3, rel=1e-9)
    assert np.array_equal(controller.command, plant.commands[-1])
    # A factor of 10 is capped at max_step_displacement (5 mm): 5 mm is the edge, not beyond.
    plant = LinearPlant(0.2 * K0)
    wide = _controller(MixedModeSettings(displacement_budget_factor=10.0,
                                         max_step_displacement=(4e-3,) * 3 + (0.05,) * 3))
    with pytest.raises(SpecimenYielding, match=r"after 4\.00 mm \(budget 4\.00 mm\)"):
        _drive(wide, [0, 0, 4000.0, 0, 0, 0], Z_LOAD, plant)
    # Room enough: the same specimen reaches the load with a factor of 6.
    plant = LinearPlant(0.2 * K0)
    result = _drive(_controller(MixedModeSettings(displacement_budget_factor=6.0)),
                    [0, 0, 4000.0, 0, 0, 0], Z_LOAD, plant)
    assert abs(result.loads[2] - 4000.0) <= 50.0


def test_the_cap_binds_the_directional_ramp_too():
    # A cap below one increment (0.5 mm) wins over the floor: the predictor's directional
    # move of 1 mm (4 kN on 4 MN/m) is cut to 0.5 mm, and the first iteration holds.
    plant = LinearPlant(K0)
    controller = _controller(MixedModeSettings(max_step_displacement=(5e-4,) * 3 + (0.05,) * 3))
    with pytest.raises(SpecimenYielding, match=r"Fz 2\.00 kN after 0\.50 mm \(budget 0\.50 mm\)"):
        _drive(controller, [0, 0, 4000.0, 0, 0, 0], Z_LOAD, plant)
    assert [c[2] for c in plant.commands] == [0.0, pytest.approx(5e-4, rel=1e-12)]


def test_a_small_load_change_gets_the_floor_of_two_increments():
    # 400 N predicts 0.1 mm (budget 0.3 mm by the factor); the floor gives 2 mm, and the
    # specimen five times softer than K reaches the load's tolerance at 0.44 mm.
    plant = LinearPlant(0.2 * K0)
    result = _drive(_controller(), [0, 0, 400.0, 0, 0, 0], Z_LOAD, plant)
    assert abs(result.loads[2] - 400.0) <= 50.0
    assert 0.3e-3 < result.command[2] < 2e-3


def test_a_load_that_does_not_move_ends_the_step_after_three_ramps():
    # The worst error stays 20 tolerances for three ramps: no secant (nothing moved), and
    # the command is still within its 2 mm budget; stagnation is what stops it.
    plant = SeizedPlant(K0)
    controller = _controller(MixedModeSettings(predictor=False))
    with pytest.raises(LoadNotApproaching,
                       match=r"^the load is not approaching its target in z: Fz 0\.00 kN against "
                             r"1\.00 kN, 20\.0 tolerances off after 3 iterations "
                             r"\(20\.0 3 iterations before\); holding$"):
        _drive(controller, [0, 0, 1000.0, 0, 0, 0], Z_LOAD, plant)
    assert len(plant.commands) == 5                          # baseline, directional, 3 ramps
    assert plant.commands[-1][2] == pytest.approx(3 * 0.85 * 1000.0 / 4e6, rel=1e-9)
    assert np.array_equal(controller.command, plant.commands[-1])


def test_a_soft_secant_must_repeat_and_motion_below_the_noise_floor_says_nothing():
    # z answers 5 % of K_zz beyond 0.1 mm. The first iterative ramp crosses 0.1 mm (secant
    # 50 %), the second is soft and counts one, the third soft one holds.
    class Plateau(LinearPlant):
        def __call__(self, command, settings):
            self.commands.append(np.array(command, float))
            z = command[2]
            fz = 4e6 * min(z, 1e-4) + 0.05 * 4e6 * max(z - 1e-4, 0.0)
            return _result(command, [0, 0, fz, 0, 0, 0])

    plant = Plateau(K0)
    controller = _controller(MixedModeSettings(predictor=False, **NO_BUDGET, **NO_STAGNATION))
    with pytest.raises(SpecimenYielding,
                       match=r"tangent stiffness 5 % of the initial one; Fz 0\.67 kN after 1\.46 mm; holding$"):
        _drive(controller, [0, 0, 1000.0, 0, 0, 0], Z_LOAD, plant)
    assert len(plant.commands) == 5        # baseline, directional, the crossing ramp, two soft ones
    # A ramp that moves less than the noise floor neither counts nor resets.
    assert controller._check_tangent([_result(np.zeros(6), np.zeros(6)),
                                      _result([0, 0, 1e-6, 0, 0, 0], [0, 0, 1.0, 0, 0, 0])],
                                     [2], np.array([1]), np.zeros(6)).tolist() == [1]


# ---- load targets against the load band, before motion -------------------------------------------
def test_a_load_target_beyond_the_load_band_is_refused_before_anything_moves():
    runner, controller = _pier()
    band = runner.limits.load
    assert band.upper[0] == pytest.approx(7592.0, abs=1.0)     # 90 % of the actuators, at zero pose
    before, command, t = _pistons(runner), list(runner.command), runner.time_s
    with pytest.raises(LimitViolation) as refused:
        controller.run_step([8000.0, 0, -20000.0, 0, 0, 0], {"x", "z"})
    events = refused.value.events
    assert [(e.kind, e.channel) for e in events] == [(LimitKind.LOAD, "x"), (LimitKind.LOAD, "z")]
    assert events[0].kind.value == "cartesian-load"
    assert (events[0].value, events[0].limit) == (8000.0, float(band.upper[0]))
    assert (events[1].value, events[1].limit) == (-20000.0, float(band.lower[2]))
    assert all(e.before_motion and e.action is band.action and e.time_s == t for e in events)
    assert "target refused" in str(refused.value)
    assert runner.time_s == t and list(runner.command) == command      # not one tick
    np.testing.assert_array_equal(_pistons(runner), before)
    assert controller._last_u is None                                 # not even the baseline ramp
    # A displacement-controlled axis's value is a displacement: never checked as a load.
    result = controller.run_step([1e-4, 0, 0, 0, 0, 0], set())
    assert result.iterations == 0


# ---- through the worker ---------------------------------------------------------------------------
@pytest.fixture
def worker(tmp_path):
    entered = make_specimen("rc-pier").elastic_stiffness()           # the default box's specimen
    w = virtual_worker(tmp_path, WorkerConfig(heartbeat_timeout_s=0,
                                              mixed_mode={"initial_stiffness": entered.tolist()}))
    yield w
    w.close()


def test_the_worker_refuses_a_load_target_beyond_the_band_at_the_command(worker):
    command, time_s = list(worker.runner.command), worker.runner.time_s
    with pytest.raises(LimitViolation, match=r"^cartesian-load limit on x: 9000 beyond 7591\.9"):
        worker._step({"target": [9000.0, 0, 0, 0, 0, 0], "load_axes": ["x"]})
    assert worker.plan is None and worker.runner.activity is None and not worker.runner.limits.latched
    assert list(worker.runner.command) == command and worker.runner.time_s == time_s


def test_the_worker_ends_a_runaway_step_with_the_reason_and_holds(worker, monkeypatch):
    events = []
    monkeypatch.setattr(worker.channel, "broadcast", lambda event, data: events.append((event, data)))
    worker._step({"target": PUSH, "load_axes": ["x"]})
    for _ in range(40_000):
        if worker.plan is None:
            break
        run_ticks(worker, 1)
    assert worker.plan is None and worker.runner.activity is None
    aborts = [data["reason"] for event, data in events if event == "abort"]
    assert len(aborts) == 1 and aborts[0].startswith("the specimen is yielding in x: ")
    assert worker.fault == "fault" and worker.phase == "fault"          # latched until the operator's reset
    runner = worker.runner
    np.testing.assert_array_equal(runner.integrator, runner.balance_offset)     # held at the strokes
    pose = runner.measured[2]
    assert 1.5e-3 < pose[0] < 2.5e-3
    run_ticks(worker, 200)              # the P loop's residual: the pistons give a little toward less load
    held = np.array(runner.measured[0])
    run_ticks(worker, 300)
    assert np.max(np.abs(np.array(runner.measured[0]) - held)) < 20e-6
    with pytest.raises(CommandError, match="reset the fault first"):
        worker._step({"target": [0, 0, 0, 0, 0, 0]})
    worker._fault_reset({})
    assert worker._step({"target": [0.001, 0, 0, 0, 0, 0]})["started"] == "step"


# ---- settings ------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, refused, accepted", [
    ("displacement_budget_factor", 0.99, 1.0), ("displacement_budget_factor", 100.1, 100.0),
    ("max_step_displacement", (0.0,) + (5e-3,) * 2 + (0.05,) * 3, (1e-6,) + (5e-3,) * 2 + (0.05,) * 3),
    ("max_step_displacement", (5.0,) * 3 + (0.05,) * 3, (0.25,) * 3 + (0.05,) * 3),
    ("max_step_displacement", (5e-3,) * 3 + (0.6,) * 3, (5e-3,) * 3 + (0.5,) * 3),
    ("yield_stiffness_fraction", 0.0, 1e-3), ("yield_stiffness_fraction", 1.0, 0.99),
    ("yield_iterations", 0, 1), ("yield_iterations", 201, 200),
    ("stagnation_iterations", 0, 1), ("stagnation_iterations", 201, 200),
    ("stagnation_fraction", 0.0, 0.01), ("stagnation_fraction", 1.0, 0.99),
])
def test_safeguard_settings_bounds(field, refused, accepted):
    with pytest.raises(ValidationError):
        MixedModeSettings(**{field: refused})
    assert getattr(MixedModeSettings(**{field: accepted}), field) == accepted


def test_safeguard_defaults():
    s = MixedModeSettings()
    assert (s.displacement_budget_factor, s.max_step_displacement) == (3.0, (5e-3,) * 3 + (0.05,) * 3)
    assert (s.yield_stiffness_fraction, s.yield_iterations) == (0.1, 2)
    assert (s.stagnation_iterations, s.stagnation_fraction) == (3, 0.2)
    assert issubclass(SpecimenYielding, LoadRunaway) and issubclass(LoadNotApproaching, LoadRunaway)
    assert issubclass(LoadRunaway, StepFault)
