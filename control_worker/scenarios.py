"""Named test sequences on the simulated box: the demo and the test bed.

A scenario is a specimen, ramp-hold settings and a list of targets: Cartesian
poses, or mixed targets whose load-controlled axes carry loads (§5.3).
:func:`run_scenario` builds the simulated box, brings pressure up (low, then
high), lets the platform settle and runs every step through the controller.

A :class:`Procedure` is a scenario of another kind: a sequence on the box that
reports figures rather than steps (``attach-and-balance``, the safe start of
§5.4.1 with the specimen bolted on).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from control_worker.control.mixed_mode import MixedModeController, MixedModeSettings, MixedStepResult
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult, StepRunner
from control_worker.control.stiffness_probe import StiffnessMeasurement, StiffnessProbe, StiffnessProbeSettings
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.simulated import SimulatedDaq
from control_worker.kinematics import Kinematics
from control_worker.limits import Limits
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel
from control_worker.simulation.specimens import make_specimen

MM = 1e-3
SETTLE_S = 0.5  # at each pressure stage before the first step


def _lateral(amplitudes_mm, axis: int = 0) -> list[np.ndarray]:
    poses = []
    for a in amplitudes_mm:
        pose = np.zeros(6)
        pose[axis] = a * MM
        poses.append(pose)
    return poses


def _cycles(peaks_mm, points_per_quarter: int) -> list[float]:
    """Increasing symmetric cycles: 0 → +a → 0 → −a → 0 for each peak a."""
    out = []
    for a in peaks_mm:
        quarter = [a * (k + 1) / points_per_quarter for k in range(points_per_quarter)]
        out += quarter + quarter[-2::-1] + [0.0] + [-q for q in quarter] + [-q for q in quarter[-2::-1]] + [0.0]
    return out


def _orbit(radius_mm: float, points: int) -> list[np.ndarray]:
    poses = []
    for k in range(1, points + 1):
        angle = 2 * math.pi * k / points
        pose = np.zeros(6)
        pose[0], pose[1] = radius_mm * MM * math.cos(angle), radius_mm * MM * math.sin(angle)
        poses.append(pose)
    return poses


def _sine_with_axial(axis: int, amplitudes, points_per_cycle: int, axial_n: float,
                     scale: float) -> list[np.ndarray]:
    """Sinusoid of increasing amplitude on one axis, constant axial force Fz (N)."""
    first = np.zeros(6)
    first[2] = axial_n
    targets = [first]
    for a in amplitudes:
        for k in range(1, points_per_cycle + 1):
            target = first.copy()
            target[axis] = a * scale * math.sin(2 * math.pi * k / points_per_cycle)
            targets.append(target)
    return targets


@dataclass(frozen=True)
class Scenario:
    """Targets are poses, or for ``load_axes`` the load (N, N·m) on those axes."""

    name: str
    description: str
    specimen: SpecimenModel
    settings: RampHoldSettings
    targets: tuple[np.ndarray, ...]
    load_axes: frozenset[str] = frozenset()
    mixed: MixedModeSettings | None = None


_LATERAL_STEPS_MM = (0.5, 1.0, 1.5, 2.0, 1.5, 1.0, 0.0, -1.0, -2.0, -1.0, 0.0)

SCENARIOS: dict[str, Scenario] = {s.name: s for s in (
    Scenario("aluminum-lateral",
             "welded aluminium column, lateral ramp-hold steps with the digital integrator "
             "(report Fig. 5.7)",
             SpecimenModel(kind="linear-beam-column"), RampHoldSettings(),
             tuple(_lateral(_LATERAL_STEPS_MM))),
    Scenario("aluminum-lateral-p-only",
             "the same steps with the proportional loop only (report Fig. 5.3)",
             SpecimenModel(kind="linear-beam-column"), RampHoldSettings(integrator=False),
             tuple(_lateral(_LATERAL_STEPS_MM))),
    Scenario("rc-pier-cyclic",
             "RC pier (Table B.1), increasing lateral cycles to ±6 mm into the inelastic range",
             SpecimenModel(kind="rc-pier"), RampHoldSettings(ramp_time_s=2.0, hold_time_s=1.0),
             tuple(_lateral(_cycles((1.0, 2.0, 4.0, 6.0), 2)))),
    Scenario("rc-pier-orbit",
             "RC pier, a circular orbit of radius 3 mm in the x-y plane (bidirectional hysteresis)",
             SpecimenModel(kind="rc-pier"), RampHoldSettings(ramp_time_s=2.0, hold_time_s=1.0),
             tuple(_orbit(3.0, 12))),
    # Report §5.3.3, Fig. 5.11: bolted aluminium column, 1350 N compression, 50 N tolerance.
    Scenario("aluminum-lateral-axial",
             "bolted-angle aluminium column: increasing lateral sine, 1350 N axial compression "
             "in load control (report Fig. 5.11)",
             SpecimenModel(kind="bolted-angle-column"), RampHoldSettings(),
             tuple(_sine_with_axial(0, (1.0, 2.0, 4.0, 6.0, 8.0), 8, 1350.0, MM)),
             frozenset({"z"}), MixedModeSettings(load_tolerance=(50.0,) * 3 + (5.0,) * 3)),
    # Fig. 5.13: RC pier, 4448 N with 40 N tolerance, into the inelastic range.
    Scenario("rc-pier-lateral-axial",
             "RC pier: increasing lateral sine into the inelastic range, 4448 N axial "
             "compression in load control (report Fig. 5.13)",
             SpecimenModel(kind="rc-pier"), RampHoldSettings(),
             tuple(_sine_with_axial(0, (1.0, 2.0, 4.0, 6.0, 8.0, 10.0), 8, 4448.0, MM)),
             frozenset({"z"}), MixedModeSettings(load_tolerance=(40.0,) * 3 + (5.0,) * 3)),
    # Fig. 5.14: RC pier torsion, 2224 N axial compression.
    Scenario("rc-pier-torsion-axial",
             "RC pier: increasing torsional sine to 4 degrees, 2224 N axial compression "
             "in load control (report Fig. 5.14)",
             SpecimenModel(kind="rc-pier"), RampHoldSettings(),
             tuple(_sine_with_axial(5, (0.5, 1.0, 2.0, 3.0, 4.0), 16, 2224.0, math.radians(1.0))),
             frozenset({"z"}), MixedModeSettings(load_tolerance=(40.0,) * 3 + (5.0,) * 3)),
)}


def scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise ValueError(f"unknown scenario {name!r}; choose one of {', '.join(SCENARIOS)}") from None


def start_box(config: SimulatedBoxConfig, settings: RampHoldSettings,
              geometry_name: str | None = None) -> StepRunner:
    """Build the simulated box and its controller, pressure up, settled."""
    box = SimulatedBox(config)
    daq = SimulatedDaq(box)
    geometry = preset(geometry_name or config.preset)
    runner = StepRunner(daq, Kinematics(geometry, config.attachment_point_m),
                        Limits.for_geometry(geometry), settings)
    settle_ticks = int(SETTLE_S / daq.period_s)
    runner.auto_balance()
    for state in (Pressure.LOW, Pressure.HIGH):
        runner.set_pressure(state)
        runner.hold(settle_ticks)
    return runner


def measure_stiffness(runner: StepRunner, settings: StiffnessProbeSettings | None = None) -> StiffnessMeasurement:
    """The stiffness probe (``control/stiffness_probe.py``) around the runner's
    target pose, blocking; the box is back at that pose when it returns."""
    procedure = StiffnessProbe(runner.kinematics, runner.limits, settings).procedure(
        runner.target_pose, runner.measured[3])
    request = next(procedure)
    while True:
        try:
            request = procedure.send(runner.run_step(*request))
        except StopIteration as done:
            return done.value


def iter_scenario(name: str, seed: int = 0) -> Iterator[StepResult | MixedStepResult]:
    """Run a named scenario step by step on a fresh simulated box."""
    chosen = scenario(name)
    runner = start_box(SimulatedBoxConfig(specimen=chosen.specimen, seed=seed), chosen.settings)
    if not chosen.load_axes:
        for target in chosen.targets:
            yield runner.run_step(target)
        return
    # The initial stiffness Jacobian as a lab gets it: probed on the box where it
    # starts (§5.3.2 took the specimen's elastic stiffness, which no controller knows).
    controller = MixedModeController(runner, measure_stiffness(runner).stiffness, chosen.mixed)
    for target in chosen.targets:
        yield controller.run_step(target, chosen.load_axes)


def run_scenario(name: str, seed: int = 0) -> list[StepResult | MixedStepResult]:
    return list(iter_scenario(name, seed))


# ---- procedures ----------------------------------------------------------------------
TABLE_4_6_LENGTH_ERRORS_M = (0.873e-3, -0.861e-3, 0.260e-3, 0.110e-3, 2.268e-3, 1.220e-3)
SKEWED_REST_STROKES_M = (1.5e-3, -1.2e-3, 1.8e-3, -1.0e-3, 0.8e-3, 1.6e-3)


def attach_and_balance(seed: int = 0) -> dict:
    """The safe start with the RC pier bolted on where the platform rests.

    The box has the report's Table 4.6 initial-length errors and rests 1-2 mm
    of stroke askew with pressure off. After ``SETTLE_S`` the pier is attached
    at that pose; the controller (nominal geometry, as before calibration)
    auto-balances, then pressure comes up low and high, ``SETTLE_S`` each.

    Parameters
    ----------
    seed : int
        Sensor-noise seed.

    Returns
    -------
    dict
        SI units. ``attach_event`` (time, true pose); ``max_force_reading_before_pressure_n``
        (load cells after attaching, pressure off); ``max_motion_at_pressure_on_m``
        (largest translation of the true control point from its balanced pose on
        any axis) and ``max_rotation_at_pressure_on_rad``; ``max_force_change_at_pressure_on_n``
        (largest change of a true actuator force); ``nominal_zero_loads`` (what the
        pier would carry at the attach pose had its zero been the nominal pose).
    """
    specimen = SpecimenModel(kind="rc-pier", attached=False)
    config = SimulatedBoxConfig(initial_length_errors_m=TABLE_4_6_LENGTH_ERRORS_M,
                                initial_strokes_m=SKEWED_REST_STROKES_M, specimen=specimen, seed=seed)
    box = SimulatedBox(config)
    daq = SimulatedDaq(box)
    geometry = preset(config.preset)
    runner = StepRunner(daq, Kinematics(geometry, config.attachment_point_m),
                        Limits.for_geometry(geometry), RampHoldSettings())
    settle_ticks = int(SETTLE_S / daq.period_s)
    runner.hold(settle_ticks)
    event = box.attach_specimen()
    before = max(max(abs(f) for f in box.read_forces()) for _ in range(100))
    runner.auto_balance()
    balanced_pose, balanced_forces = box.pose.copy(), np.array(box.forces)
    motion = rotation = force_change = 0.0
    for state in (Pressure.LOW, Pressure.HIGH):
        runner.set_pressure(state)
        for _ in range(settle_ticks):
            runner.hold(1)
            moved = np.abs(box.pose - balanced_pose)
            motion, rotation = max(motion, float(moved[:3].max())), max(rotation, float(moved[3:].max()))
            force_change = max(force_change, float(np.abs(np.array(box.forces) - balanced_forces).max()))
    nominal_zero = make_specimen(specimen.kind, **specimen.params).peek(np.array(event.pose))
    return {"initial_length_errors_m": list(TABLE_4_6_LENGTH_ERRORS_M),
            "rest_strokes_m": list(SKEWED_REST_STROKES_M),
            "attach_event": event.to_dict(),
            "max_force_reading_before_pressure_n": before,
            "max_motion_at_pressure_on_m": motion,
            "max_rotation_at_pressure_on_rad": rotation,
            "max_force_change_at_pressure_on_n": force_change,
            "final_pressure": box.pressure.value,
            "final_loads": [float(v) for v in box.loads],
            "nominal_zero_loads": [float(v) for v in nominal_zero]}


@dataclass(frozen=True)
class Procedure:
    """A scenario that reports figures of a sequence on the box, not steps."""

    name: str
    description: str
    specimen: SpecimenModel
    run: Callable[[int], dict]


PROCEDURES: dict[str, Procedure] = {p.name: p for p in (
    Procedure("attach-and-balance",
              "RC pier attached where a box with the Table 4.6 length errors rests 1-2 mm "
              "askew, pressure off; auto-balance, then pressure low and high (report §5.4.1)",
              SpecimenModel(kind="rc-pier", attached=False), attach_and_balance),
)}
