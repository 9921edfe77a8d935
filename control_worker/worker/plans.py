"""Plans: multi-step procedures as generators the worker's loop advances.

A plan yields requests and receives what they produced:
``("step", pose, settings)`` and ``("stroke-step", strokes, settings)`` get the
:class:`StepResult`, ``("function", settings)`` gets None, ``("record",
result)`` asks for a completed step to go into the journal, ``("trajectory", test)``
runs a continuous test (``control/continuous.py``) to its end and gets None, ``("read", n)``
holds the command for n ticks and gets the ``(poses, strokes)`` arrays read in
them (the external instrument, NaN without one, and the LVDTs; the
calibration's stops, ``control_worker.calibration.plan``), and ``("iteration",
n)`` says that the next ramp is the n-th iterative ramp of a mixed-mode step
(0: not yet iterating; published as the ``iteration`` signal), and ``("progress",
k, n, of)`` says the plan is at the k-th of its n parts (``of``: "row", "ramp"; the
worker's ``status`` shows it). Its return value is
the plan's result. The loop starts each request on the controller when the
previous one is done, so a plan never blocks a tick (the bluesky idea of
procedures as message generators).
"""

from __future__ import annotations

import itertools
from collections.abc import Generator, Sequence

import numpy as np

from control_worker.control.continuous import ContinuousTest
from control_worker.control.function_generator import FunctionSettings
from control_worker.control.mixed_mode import MixedModeController, MixedStepResult
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepResult
from control_worker.control.stiffness_probe import StiffnessMeasurement, StiffnessProbe

Plan = Generator[tuple, object, object]
#: The stiffness probe's ramps (StiffnessProbe.procedure): the baseline, then for each of
#: the six DOFs three probes and the ramp back to the start.
PROBE_RAMPS = 1 + 6 * 4


def ramp_step(pose, settings: RampHoldSettings | None = None) -> Plan:
    result = yield ("step", np.asarray(pose, dtype=float), settings)
    yield ("record", result)
    return result


def stroke_step(strokes, settings: RampHoldSettings | None = None) -> Plan:
    result = yield ("stroke-step", np.asarray(strokes, dtype=float), settings)
    yield ("record", result)
    return result


def mixed_step(controller: MixedModeController, target, modes) -> Generator[tuple, StepResult,
                                                                             MixedStepResult]:
    """A mixed load/displacement step (§5.3) as ramp requests.

    The procedure ramps with ``settings.directional`` once (Eqs. 5.7-5.8), after
    an optional zero-length baseline, then with ``settings.iterative`` until
    the loads converge (Eq. 5.18): the ramps after the directional one are the
    iterations.

    The procedure starts here, when the plan is made: a load target outside the
    Cartesian load band raises :class:`~control_worker.limits.LimitViolation` to
    whoever asked for the step (the command is refused), nothing having moved.
    """
    procedure = controller.procedure(target, modes)
    return _mixed_ramps(controller, procedure, next(procedure))


def _mixed_ramps(controller: MixedModeController, procedure, request) -> Generator[tuple, StepResult,
                                                                                   MixedStepResult]:
    iteration, directional_done = 0, False
    while True:
        if directional_done:
            iteration += 1
            yield ("iteration", iteration)
        directional_done = directional_done or request[1] is controller.settings.directional
        result = yield ("step", *request)
        try:
            request = procedure.send(result)
        except StopIteration as done:
            yield ("iteration", 0)
            yield ("record", done.value)
            return done.value


def measure_stiffness(probe: StiffnessProbe, start_pose, start_loads) -> Generator[tuple, StepResult,
                                                                                  StiffnessMeasurement]:
    """The stiffness probe's ramps as step requests; the measurement is journaled
    as a record of its own kind (``stiffness-probe``) and returned."""
    procedure = probe.procedure(start_pose, start_loads)
    request = next(procedure)
    for ramp in itertools.count(1):
        yield ("progress", ramp, PROBE_RAMPS, "ramp")
        result = yield ("step", *request)
        try:
            request = procedure.send(result)
        except StopIteration as done:
            yield ("record", done.value)
            return done.value


def function(settings: FunctionSettings, centre_step: Sequence[float] | None) -> Plan:
    """Ramp to the centre (when the offset is not zero), then the waveform."""
    if centre_step is not None:
        kind = "step" if settings.space == "cartesian" else "stroke-step"
        yield (kind, np.asarray(centre_step, dtype=float), None)
    yield ("function", settings.model_copy(update={"offset": (0.0,) * 6}))


def continuous_path(test: ContinuousTest, runner, rows: int | None = None) -> Generator[tuple, object, list]:
    """A continuous path (``test``: a playlist's rows already given to it, checked, or targets
    posted as it runs): it runs to its end, then each target's sample is journaled as a step (a
    mixed step when DOFs are held in load), numbered after the runner's last step."""
    if rows is not None:
        yield ("progress", 0, rows, "row")
    yield ("trajectory", test)
    rows = test.reached if rows is None else rows
    results = []
    for sample in test.samples:
        runner.step_count += 1
        result = _sample_result(test, runner, sample)
        results.append(result)
        yield ("record", result)
    yield ("progress", rows, rows, "row")
    return results


def _sample_result(test: ContinuousTest, runner, sample) -> StepResult | MixedStepResult:
    """A continuous path's sample as the record of a step: what was measured at the instant
    the row was reached (nothing averaged; no convergence phase)."""
    target_pose = sample.command.copy()
    target_pose[test.displacement_axes] = sample.target[test.displacement_axes]
    step = StepResult(step=runner.step_count, target=target_pose, target_strokes=runner.kinematics.inverse(target_pose),
                      measured=sample.measured, loads=sample.loads, strokes=sample.strokes, forces=sample.forces,
                      commands=runner.kinematics.inverse(sample.command), iterations=0, converged=True,
                      convergence_time_s=0.0, duration_s=test.path.ticks_per_step * runner.daq.period_s)
    if not test.load_axes:
        return step
    loop = test.load_loop
    return MixedStepResult(step=runner.step_count, target=sample.target, modes=test.modes, command=sample.command,
                           measured=sample.measured, loads=sample.loads, iterations=0, converged=True,
                           stiffness=loop.stiffness.copy(), broyden_updates=loop.updates, ramps=[step])


def playlist(items: Sequence[tuple[np.ndarray, frozenset[str]]],
             controller_for_mixed) -> Generator[tuple, object, list]:
    """Targets in order: a pose, or a target with load-controlled axes (mixed)."""
    results = []
    for row, (target, load_axes) in enumerate(items, 1):
        yield ("progress", row, len(items), "row")
        if load_axes:
            results.append((yield from mixed_step(controller_for_mixed(), target, load_axes)))
        else:
            results.append((yield from ramp_step(target)))
    return results
