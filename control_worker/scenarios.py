"""Named test sequences on the simulated box: the demo and the test bed.

A scenario is a specimen, ramp-hold settings and a list of targets: Cartesian
poses, or mixed targets whose load-controlled axes carry loads (§5.3).
:func:`run_scenario` builds the simulated box, brings pressure up (low, then
high), lets the platform settle and runs every step through the controller.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from control_worker.control.mixed_mode import MixedModeController, MixedModeSettings, MixedStepResult
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult, StepRunner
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


def iter_scenario(name: str, seed: int = 0) -> Iterator[StepResult | MixedStepResult]:
    """Run a named scenario step by step on a fresh simulated box."""
    chosen = scenario(name)
    runner = start_box(SimulatedBoxConfig(specimen=chosen.specimen, seed=seed), chosen.settings)
    if not chosen.load_axes:
        for target in chosen.targets:
            yield runner.run_step(target)
        return
    # The initial stiffness Jacobian: the specimen's elastic stiffness (§5.3.2).
    stiffness = make_specimen(chosen.specimen.kind, **chosen.specimen.params).elastic_stiffness()
    controller = MixedModeController(runner, stiffness, chosen.mixed)
    for target in chosen.targets:
        yield controller.run_step(target, chosen.load_axes)


def run_scenario(name: str, seed: int = 0) -> list[StepResult | MixedStepResult]:
    return list(iter_scenario(name, seed))
