"""Per-tick protections, each tested so that the deliberate bug named in its
docstring makes the test fail, and the limits' bounds cache.

The runner's groups drive the simulated box tick by tick (``tick``, then the
DAQ's clock, as the worker's loop does) and assert what the box did: the trip
raised, where it held, the commands written. The Broyden group feeds the
mixed-mode procedure ramps measured on a linear plant of known stiffness; the
bounds group checks :class:`Limits` alone.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from control_worker.control.mixed_mode import MixedModeController, MixedModeSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, preset
from control_worker.limit_settings import BandSettings, LimitSettings
from control_worker.limits import RATED_SPEED_M_S, Band, LimitKind, Limits, LimitViolation
from control_worker.scenarios import start_box
from control_worker.simulation.config import SimulatedBoxConfig, SpecimenModel

FAST = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2, convergence_timeout_s=10.0)
EMPTY = SimulatedBoxConfig(specimen=SpecimenModel(kind="none"))
COLUMN = SimulatedBoxConfig(specimen=SpecimenModel(kind="linear-beam-column"))
PRESET = "fifth-scale-left"


class CommandLog:
    """Wraps a DAQ and keeps every command written with the DAQ's time (s, m)."""

    def __init__(self, daq):
        self._daq = daq
        self.written: list[tuple[float, list[float]]] = []

    def __getattr__(self, name):
        return getattr(self._daq, name)

    def write_commands(self, strokes):
        self.written.append((self._daq.time_s, list(strokes)))
        self._daq.write_commands(strokes)


def _runner(config: SimulatedBoxConfig = EMPTY, settings: RampHoldSettings = FAST):
    runner = start_box(config, settings)
    runner.daq = CommandLog(runner.daq)
    return runner


def _ticks(runner, seconds: float) -> int:
    return round(seconds / runner.daq.period_s)


# ---- 1. the Cartesian pose band, every tick of a ramp --------------------------------------
def test_pose_band_trips_during_the_ramp_and_holds():
    """Deliberate bug: ``Limits.check_cartesian`` skips the pose band (only targets,
    checked at a step's start, are refused). The ramp to x = 3 mm crosses a band
    narrowed to 1 mm after the step started: it must trip there, mid-ramp, and hold."""
    runner = _runner()
    runner.start_step([3e-3, 0, 0, 0, 0, 0])
    band = runner.limits.displacement
    upper = np.array(band.upper)
    upper[0] = 1e-3
    runner.limits.displacement = Band(band.lower, upper, band.action)
    phases = []
    with pytest.raises(LimitViolation) as trip:
        for _ in range(_ticks(runner, FAST.ramp_time_s + FAST.hold_time_s + 1.0)):
            phases.append(runner.phase)
            runner._advance()
    (event,) = trip.value.events
    assert (event.kind, event.channel, event.limit) == (LimitKind.DISPLACEMENT, "x", 1e-3)
    assert phases[-1] == "ramp"                                  # tripped during motion
    assert 1e-3 < event.value < 1.05e-3                          # the tick it crossed, not later
    assert runner.activity is None and runner.phase == "stopped"
    x = []
    for _ in range(_ticks(runner, 1.0)):                         # latched: holds quietly
        runner._advance()
        x.append(runner.measured[2][0])
    assert max(x) < 1.2e-3                                       # never went on toward 3 mm


# ---- 2. limits checked while idle and holding ------------------------------------------------
@pytest.fixture
def loaded_column():
    """A box that has pushed the aluminium column 2 mm in x and now holds there."""
    runner = _runner(COLUMN)
    runner.run_step([2e-3, 0, 0, 0, 0, 0])
    runner.hold(_ticks(runner, 0.1))
    return runner


def _lowered_below(band: Band, channel: int, present: float) -> Band:
    """The band with ``channel``'s bound on the side of ``present`` moved to half of it."""
    lower, upper = np.array(band.lower), np.array(band.upper)
    if present > 0:
        upper[channel] = 0.5 * present
    else:
        lower[channel] = 0.5 * present
    return Band(lower, upper, band.action)


@pytest.mark.parametrize("band_name, kind, reading", [
    ("force", LimitKind.FORCE, 1), ("load", LimitKind.LOAD, 3)])
def test_band_lowered_below_the_present_load_trips_while_idle(loaded_column, band_name, kind, reading):
    """Deliberate bug: ``StepRunner.tick`` skips the limit checks when no activity
    runs (idle, holding after a step). A band lowered below the load the specimen
    carries now must trip at the next idle tick, and the box hold where it is."""
    runner = loaded_column
    assert runner.activity is None and runner.phase == "idle"
    values = np.array(runner.measured[reading])
    channel = int(np.argmax(np.abs(values)))
    assert abs(values[channel]) > 100.0                          # a load worth a band: > 100 N
    band = getattr(runner.limits, band_name)
    setattr(runner.limits, band_name, _lowered_below(band, channel, values[channel]))
    ticks = runner.tick_count
    with pytest.raises(LimitViolation) as trip:
        runner.hold(_ticks(runner, 0.1))
    assert runner.tick_count == ticks                            # the first tick tripped (uncounted)
    names = ACTUATOR_NAMES if kind is LimitKind.FORCE else DOF_NAMES
    assert (kind, names[channel]) in {(e.kind, e.channel) for e in trip.value.events}
    assert runner.phase == "stopped"
    np.testing.assert_allclose(runner.command, np.add(runner.measured[0], runner.balance_offset),
                               atol=1e-12)                       # held at the strokes it tripped at


class CreepingLoad:
    """Wraps a DAQ: one load cell's reading grows by ``rate_n_s`` (N/s) from now on,
    as a specimen's load creeps while the box holds."""

    def __init__(self, daq, channel: int, rate_n_s: float):
        self._daq, self.channel, self.rate_n_s = daq, channel, rate_n_s
        self.start_s = daq.time_s

    def __getattr__(self, name):
        return getattr(self._daq, name)

    def read_forces(self):
        forces = list(self._daq.read_forces())
        forces[self.channel] += self.rate_n_s * (self._daq.time_s - self.start_s)
        return forces


def test_a_load_creeping_past_its_band_trips_while_holding(loaded_column):
    """Deliberate bug: no limit checks while idle or holding. The load on the most
    loaded actuator creeps outward at 20 kN/s while the box holds after its step:
    it must trip as it crosses the force band, within a few ticks of the crossing."""
    runner = loaded_column
    forces = np.array(runner.measured[1])
    channel = int(np.argmax(np.abs(forces)))
    direction = math.copysign(1.0, forces[channel])
    runner.daq = CreepingLoad(runner.daq, channel, direction * 20e3)
    bound = runner.limits.force.upper[channel] if direction > 0 else runner.limits.force.lower[channel]
    with pytest.raises(LimitViolation) as trip:
        runner.hold(_ticks(runner, 1.0))
    (event,) = trip.value.events
    assert (event.kind, event.channel, event.limit) == (LimitKind.FORCE, ACTUATOR_NAMES[channel], bound)
    assert abs(event.value - bound) < 100.0                      # 20 N per tick: caught as it crossed
    assert runner.phase == "stopped"


# ---- 3. the per-tick command cap ----------------------------------------------------------
def test_a_ramp_asking_for_a_jump_is_limited_per_tick(monkeypatch):
    """Deliberate bug: the per-tick command cap (rated speed × period × 1.1, 55 µm at
    1 kHz) raised to 500 m. A one-tick ramp asks X1 and X2 to jump 3 mm: every tick's
    command change must stay within the rated speed, the jump arriving as a slope.

    Such a ramp is refused before motion (``test_step_runner_safety``); the cap is
    the defence behind that check, so the check is switched off here, as a bug in
    it (or a late tick) would."""
    settings = RampHoldSettings(ramp_time_s=1e-3, hold_time_s=0.2, convergence_timeout_s=10.0)
    runner = _runner(settings=settings)
    monkeypatch.setattr(runner, "_refuse_too_fast_ramp", lambda strokes, ramp_time_s: None)
    cap = 1.1 * RATED_SPEED_M_S[PRESET] * runner.daq.period_s
    target = np.array(runner.target_strokes)
    target[:2] += 3e-3
    before = list(runner.command)
    result = runner.run_stroke_step(target)
    written = np.array([before] + [c for _, c in runner.daq.written])
    largest = np.abs(np.diff(written, axis=0)).max()
    assert largest <= cap * (1 + 1e-9)
    assert largest > 0.9 * cap                                   # the cap bound: the ramp asked for more
    np.testing.assert_allclose(result.strokes[:2], target[:2], atol=1e-4)       # arrived, later


# ---- 4. the ramp's profile, to its last tick ----------------------------------------------
def test_ramp_commands_follow_the_half_sine_to_the_end():
    """Deliberate bug: the ramp ends at 0.9·T_R and the command jumps the last 2.5 %
    of the span. Every command written during the ramp must be Eq. 5.1's half-sine
    at that tick's time (start + span·(1 − cos(π t / T_R)) / 2, plus the integrator
    constant), the ticks just before T_R included; the first after it is the target."""
    runner = _runner()
    start, integrator, t0 = np.array(runner.target_strokes), np.array(runner.integrator), runner.time_s
    pose = [3e-3, 0, 0, 1e-3, 0, 0]
    target = runner.kinematics.inverse(pose)
    runner.run_step(pose)
    ramp_time = FAST.ramp_time_s
    checked = 0
    last_elapsed = 0.0
    for time_s, command in runner.daq.written:
        elapsed = time_s - t0
        if elapsed < 0:
            continue
        if elapsed < ramp_time:
            profile = start + (target - start) * 0.5 * (1.0 - math.cos(math.pi * elapsed / ramp_time))
            np.testing.assert_allclose(command, profile + integrator, rtol=0, atol=1e-12,
                                       err_msg=f"ramp command at t = {elapsed:.4f} s of {ramp_time} s")
            checked, last_elapsed = checked + 1, elapsed
        else:
            np.testing.assert_allclose(command, target + integrator, rtol=0, atol=1e-12)
            break
    assert checked >= _ticks(runner, ramp_time) - 1
    assert last_elapsed > ramp_time - 1.5 * runner.daq.period_s


# ---- 5. the Broyden update's noise floor ------------------------------------------------------
K_TRUE = np.diag([2e6, 3e6, 5e7, 4e5, 4e5, 1e5])     # N/m and N·m/rad, the plant below


def _linear_result(command) -> StepResult:
    """What a ramp to ``command`` measures on a plant whose pose is its command and
    whose loads are K_TRUE times the pose (no noise)."""
    zero = np.zeros(6)
    pose = np.array(command, dtype=float)
    return StepResult(step=0, target=pose, target_strokes=zero, measured=pose, loads=K_TRUE @ pose,
                      strokes=zero, forces=zero, commands=zero, iterations=0, converged=True,
                      convergence_time_s=0.0, duration_s=0.0)


def _run_mixed(controller: MixedModeController, target, modes):
    procedure = controller.procedure(target, modes)
    request = next(procedure)
    while True:
        try:
            request = procedure.send(_linear_result(request[0]))
        except StopIteration as done:
            return done.value


class _RunnerAtRest:
    target_pose = np.zeros(6)


def test_broyden_updates_on_increments_above_the_floor_and_not_below():
    """Deliberate bug: the noise-floor test ``all`` → ``any``, so a ramp that moves
    only some DOFs (every one of a mixed step's ramps) skips the update. x moved
    1 mm under displacement control, z loaded to 10 kN: each ramp must update K̃ to
    the plant's secant (Eq. 5.9); a ramp moving 1 µm (below the 3 µm floor) must not."""
    initial = K_TRUE @ np.diag([0.5, 0.5, 0.8, 1.0, 1.0, 1.0])       # x, y and z stiffness wrong
    controller = MixedModeController(_RunnerAtRest(), initial,
                                     MixedModeSettings(predictor=False, gain=(1.0,) * 6))
    target = np.array([1e-3, 0, 10e3, 0, 0, 0])
    result = _run_mixed(controller, target, {"z"})
    assert result.broyden_updates == result.iterations + 1      # the directional ramp and each iteration
    assert result.iterations == 2                                # 12.5 kN, then 10 kN
    np.testing.assert_allclose(result.stiffness[:, 0], K_TRUE[:, 0], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(result.stiffness[:, 2], K_TRUE[:, 2], rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(result.stiffness[:, 1], initial[:, 1])        # y never moved

    below = _run_mixed(controller, target + [1e-6, 0, 0, 0, 0, 0], {"z"})
    assert (below.iterations, below.broyden_updates) == (0, 0)
    np.testing.assert_array_equal(below.stiffness, result.stiffness)


# ---- the per-tick bounds: never stale ----------------------------------------------------------
ZERO = [0.0] * 6
X1_AT_350_N = [350.0, 0.0, 0.0, 0.0, 0.0, 0.0]


def test_band_replaced_twice_before_the_next_tick_trips():
    """A latent bug: bounds cached by ``id()`` of the bands. A band replaced
    twice between two ticks lets the last one reuse the first one's address, and the
    first's bounds stay in force: 350 N did not trip a 300 N band in 199 of 200 trials
    (163-199 of 200 here on commit 1c715cb, the last with that cache)."""
    geometry = preset(PRESET)
    missed = 0
    for _ in range(200):
        limits = Limits.for_geometry(geometry)
        limits.check_actuators(ZERO, ZERO, None, 0.0)
        limits.force = Band.symmetric(1000.0)
        limits.force = Band.symmetric(300.0)
        events = limits.check_actuators(ZERO, X1_AT_350_N, None, 1e-3)
        missed += [(e.kind, e.channel) for e in events] != [(LimitKind.FORCE, "X1")]
    assert missed == 0, f"350 N did not trip the 300 N band in {missed} of 200 trials"


def test_a_band_cannot_change_behind_the_limits_back():
    """A band's bounds are fixed when it is made: its arrays are read-only and its
    fields cannot be reassigned (either would leave the per-tick bounds stale), and
    the arrays it was made from are copied, not shared."""
    limits = Limits.for_geometry(preset(PRESET))
    upper = np.full(6, 300.0)
    limits.force = Band(-upper, upper)
    upper[:] = 1e9                                               # the caller's array, not the band's
    with pytest.raises(ValueError, match="read-only"):
        limits.force.upper[0] = 1e9
    with pytest.raises(ValueError, match="read-only"):
        limits.force.lower[:] = -1e9
    with pytest.raises(dataclasses.FrozenInstanceError):
        limits.force.upper = np.full(6, 1e9)
    assert limits.force.upper.tolist() == [300.0] * 6
    events = limits.check_actuators(ZERO, X1_AT_350_N, None, 0.0)
    assert [(e.kind, e.channel, e.limit) for e in events] == [(LimitKind.FORCE, "X1", 300.0)]


def test_limits_replaced_through_the_settings_trip_at_the_next_tick(loaded_column):
    """The worker's configuration path: a new :class:`LimitSettings` built into
    :class:`Limits` and given to the runner. A force band below the present load
    trips at the next idle tick."""
    runner = loaded_column
    forces = np.array(runner.measured[1])
    channel = int(np.argmax(np.abs(forces)))
    settings = LimitSettings.for_preset(PRESET)
    half = np.array(settings.force.upper)
    half[channel] = 0.5 * abs(forces[channel])
    tight = LimitSettings.model_validate({**settings.model_dump(),
                                          "force": BandSettings.symmetric(half).model_dump()})
    runner.limits = tight.build(preset(PRESET))
    ticks = runner.tick_count
    with pytest.raises(LimitViolation) as trip:
        runner.hold(_ticks(runner, 0.1))
    assert runner.tick_count == ticks                            # the first tick tripped (uncounted)
    assert (LimitKind.FORCE, ACTUATOR_NAMES[channel]) in {(e.kind, e.channel) for e in trip.value.events}


def test_the_rated_speed_the_runner_caps_by_cannot_change_behind_it():
    """The runner derives its per-tick command cap from the limits' rated speed when
    it adopts them; a rated speed changed afterwards on the same object would leave
    the cap stale. It is fixed (a new speed is a new :class:`Limits`)."""
    runner = _runner()
    limits = runner.limits
    with pytest.raises(AttributeError):
        limits.rated_speed_m_s = [5e2] * 6
    with pytest.raises(TypeError):
        limits.rated_speed_m_s[0] = 5e2
    assert runner.max_command_step_m == pytest.approx(
        [1.1 * v * runner.daq.period_s for v in limits.rated_speed_m_s])
