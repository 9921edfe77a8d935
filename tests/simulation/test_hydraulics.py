"""The simulated hydraulics: DAC, valve flow with load pressure, oil column, mass.

The compiled core and the reference agree bit for bit; the physics shows
where it must: an oil column that is a spring in series with the specimen,
closed valves with the pressure off that still give, a quantised command,
and the leakage's residual error of Fig. 5.4.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from control_worker import compiled
from control_worker.geometry import preset
from control_worker.hardware.daq import Pressure
from control_worker.simulation.actuators import ActuatorBank
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import ActuatorModel, SimulatedBoxConfig
from control_worker.simulation.hydraulics import HydraulicsReference, substeps_for

needs_kernels = pytest.mark.skipif(compiled.kernel("HydraulicsCore") is None,
                                   reason="control_worker._kernels is not built")
GEOMETRY = preset("fifth-scale-left")


def _cores(rng):
    six = [rng.uniform(2e-4, 5e-4, 6), rng.uniform(0.02, 0.06, 6), rng.uniform(2e-6, 1e-5, 6),
           rng.uniform(1e-5, 3e-5, 6), rng.uniform(1e-14, 1e-12, 6), rng.normal(0, 0.005, 6),
           1 + rng.normal(0, 0.002, 6), rng.uniform(5e-7, 2e-6, 6)]
    scalars = (rng.uniform(200, 1000), 20.7e6, rng.uniform(4e8, 1e9), rng.uniform(0, 5000),
               rng.uniform(0.5, 3), rng.choice([0.25, 0.4]), 0.005)
    args = [v.tolist() for v in six] + list(scalars)
    return HydraulicsReference(*args), compiled.kernel("HydraulicsCore")(*args)


def _state(core):
    return (core.strokes, core.velocities, core.pressures, core.spools, core.valves, core.commands,
            core.oil_delivered, core.rod_forces())


@needs_kernels
def test_compiled_hydraulics_are_bit_for_bit_the_reference():
    rng = np.random.default_rng(11)
    for trial in range(20):
        reference, fast = _cores(rng)
        minv = np.linalg.inv(np.diag(rng.uniform(5, 30, 6)) + rng.normal(0, 0.5, (6, 6)) * 0.1)
        stiffness = rng.normal(0, 1e5, (6, 6))
        stiffness = stiffness @ stiffness.T
        for core in (reference, fast):
            core.set_dynamics(minv.ravel().tolist(), stiffness.ravel().tolist())
            core.set_state(rng.uniform(-0.01, 0.01, 6).tolist() if core is reference else reference.strokes,
                           [0.0] * 6)
        commands = rng.normal(0, 0.02, 6)       # some beyond the stroke range: clipped
        commands[trial % 6] = [math.nan, math.inf, -math.inf, 0.0, 0.1, -0.1][trial % 6]
        for tick in range(200):
            if tick % 50 == 0:
                commands = commands + rng.normal(0, 0.002, 6)
            forces = rng.normal(0, 3000, 6).tolist()
            pressure = [2, 1, 0][tick // 70]
            stalled = -1 if trial % 3 else trial % 6
            for core in (reference, fast):
                core.write_commands(commands.tolist())
                core.advance(forces, pressure, 1e-3, 7, stalled)
            for got, want in zip(_state(fast), _state(reference)):
                assert np.array_equal(got, want, equal_nan=True)   # a NaN command stays NaN
    with pytest.raises(ValueError):
        fast.set_dynamics([0.0] * 35, [0.0] * 36)
    with pytest.raises(ValueError):
        fast.advance([0.0] * 6, 2, 1e-3, 0, -1)
    with pytest.raises((ValueError, TypeError)):
        fast.write_commands([0.0] * 5)


def test_the_dac_quantises_to_sixteen_bits_over_the_stroke_range():
    box = SimulatedBox(SimulatedBoxConfig(specimen={"kind": "none"}))
    step = 2 * GEOMETRY.stroke_limit_m / 2 ** 16           # 1.55 µm on X, 0.78 µm on Z
    box.command([1.0e-6, 1.0e-6, 1.0e-6, 0.5e-6, 0.3e-6, 1.0])
    written = np.array(box.actuators.commands)
    assert written[:5] == pytest.approx([step[0], step[1], step[2], step[3], 0.0])
    assert written[5] == GEOMETRY.stroke_limit_m[5]         # clipped to the range
    assert np.all(np.abs(np.round(written / step) * step - written) < 1e-15)
    box.command([math.nan] + [0.0] * 5)                     # a NaN closes that valve
    assert math.isnan(box.actuators.commands[0])
    box.set_pressure(Pressure.HIGH)
    box.advance(1e-3)
    assert box.actuators.valve[0] == 0.0


def _stiff_axial_box(**actuators):
    """The aluminium column (axial 125 kN/mm) under the platform, pressure high,
    no valve null, no noise."""
    actuators.setdefault("null_offset", (0.0,) * 6)
    config = SimulatedBoxConfig(specimen={"kind": "linear-beam-column"},
                                actuators=ActuatorModel(**actuators),
                                sensors={"lvdt_noise_m": 0.0, "load_cell_noise_n": 0.0})
    box = SimulatedBox(config)
    box.set_pressure(Pressure.HIGH)
    return box


def _run(box, ticks):
    for _ in range(ticks):
        box.advance(1e-3)


def test_the_oil_column_is_a_spring_in_series_with_a_stiff_specimen():
    # Against a stiff specimen the valve's oil goes mostly into compressing the
    # oil: the force per unit of "valve displacement" (delivered oil / A) is the
    # series stiffness k_oil·k_s/(k_oil + k_s), not the specimen's k_s.
    # (No leakage here: leaked oil would count as displacement too.)
    box = _stiff_axial_box(leakage_m_s_per_n=0.0)
    bank = box.actuators
    z = [3, 4, 5]
    k_specimen = box.specimen.elastic_stiffness()[2, 2]
    k_oil = sum(bank.oil_stiffness_n_m[j] for j in z)          # the three Z columns in parallel
    assert k_oil == pytest.approx(3 * 11.8e6, rel=0.02)        # of the order of the pier's 22.7 kN/mm
    oil0 = np.array(bank.oil_delivered_m3)
    box.command([0.0, 0.0, 0.0] + [20e-6] * 3)                 # push 20 µm down on Z
    _run(box, 400)
    delivered = (np.array(bank.oil_delivered_m3) - oil0)[z] / np.array(bank.area_m2)[z]
    series = 1 / (1 / k_oil + 1 / k_specimen)
    slope = box.loads[2] / delivered.mean()
    assert slope == pytest.approx(series, rel=0.05)
    assert slope < 0.3 * k_specimen                            # a rigid oil column would give k_s
    # the pistons went (most of the way, a stiff load slows them) where the loop puts them
    assert np.array(bank.strokes)[z] == pytest.approx([20e-6] * 3, abs=2e-6)


def test_with_the_pressure_off_the_valves_close_and_the_oil_holds_or_leaks():
    held = _stiff_axial_box(leakage_m_s_per_n=0.0)
    leaky = _stiff_axial_box()
    for box in (held, leaky):
        box.command([0.0] * 3 + [50e-6] * 3)
        _run(box, 1500)
        loaded = box.loads[2]
        assert loaded > 1e3
        box.set_pressure(Pressure.OFF)
        oil = list(box.actuators.oil_delivered_m3)
        box.command([0.0] * 6)                                 # the valves cannot act on this
        _run(box, 200)
        assert box.actuators.oil_delivered_m3 == oil           # closed: no flow
        if box is held:                                        # the trapped oil holds the load
            assert box.loads[2] == pytest.approx(loaded, rel=1e-3)
        else:                                                  # oil leaks across the pistons:
            assert box.loads[2] < 0.5 * loaded                 # the specimen unloads


def test_leakage_leaves_the_residual_error_of_fig_5_4_under_load():
    # A P loop holding a load f settles c_leak·f/(v_max·Kp) short of its command:
    # against the stiff column, most of a 40 µm command.
    model = ActuatorModel()
    box = _stiff_axial_box()
    box.command([0.0] * 3 + [40e-6] * 3)
    _run(box, 1500)
    forces = np.array(box.actuators.rod_forces())[3:]
    errors = np.array(box.actuators.commands)[3:] - np.array(box.actuators.strokes)[3:]
    stall = model.stall_force_factor * GEOMETRY.force_capacity_n[3:]
    # the valve opening that feeds the leak, c_leak·f/v_max, with the orifice's √(1 − f/f_stall)
    expected = (model.leakage_m_s_per_n * forces
                / (model.max_speed_m_s * model.proportional_gain_per_m * np.sqrt(1 - forces / stall)))
    assert forces.min() > 150.0
    assert errors == pytest.approx(expected, rel=0.01)
    assert errors.min() > 20e-6


def test_the_oil_column_resonance_is_damped_and_stable():
    # A 1 mm step with no specimen: the piston follows the loop (~6 Hz) with no
    # sustained ringing from the ~130 Hz oil-column mode.
    box = SimulatedBox(SimulatedBoxConfig(specimen={"kind": "none"}, actuators={"null_offset": (0.0,) * 6},
                                          sensors={"lvdt_noise_m": 0.0, "load_cell_noise_n": 0.0}))
    box.set_pressure(Pressure.HIGH)
    box.command([0.0] * 3 + [1e-3, 1e-3, 1e-3])
    strokes = []
    for _ in range(600):
        box.advance(1e-3)
        strokes.append(box.actuators.strokes[3])
    strokes = np.array(strokes)
    assert strokes[-1] == pytest.approx(1e-3, abs=5e-6)
    assert strokes.max() < 1.02e-3                             # no overshoot to speak of
    tail = strokes[-100:]
    assert tail.max() - tail.min() < 2e-6                      # settled, no limit cycle


def test_the_bank_refuses_masses_no_box_has():
    bank = ActuatorBank(ActuatorModel(piston_mass_kg=1e-6), GEOMETRY.force_capacity_n,
                        GEOMETRY.stroke_limit_m, [0.0] * 6)
    with pytest.raises(ValueError, match="plausible mass"):
        bank.substeps(1e-3)


def test_substeps_keep_the_stiffest_mode_resolved():
    minv = np.eye(6) / 10.0
    n = substeps_for(1e-3, minv, np.zeros((6, 6)), [1e7] * 6)
    assert math.sqrt(1e7 / 10.0) * 1e-3 / n <= 0.2 < math.sqrt(1e7 / 10.0) * 1e-3 / (n - 1)
