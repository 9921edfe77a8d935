"""Fresh verification runs inside a worker plan (report §4.3.4 step 8, Tables 4.7-4.8).

Before identifying, and again after on the updated model (not yet accepted:
:mod:`control_worker.calibration.box_model`), the plan drives the report's
single-axis moves ±a_i (:func:`verification.default_amplitudes`) and combined
poses no calibration uses, as stroke steps through the worker's step
machinery (the limits and the rated-speed cap apply), and measures each stop
externally. Displacements are from the mean of the zero-pose readings before
and after, as :func:`verification.verify` and :func:`verification.verify_poses`
take them, and in box axes through the model's instrument frame. The
before/after :class:`VerificationResult` gives Tables 4.7 (crosstalk) and 4.8
(accuracy); the :class:`HeldOutResult` the errors on the held-out poses.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from control_worker.calibration.box_model import BoxModel
from control_worker.calibration.full import random_poses
from control_worker.calibration.procedure import move_requests, reading
from control_worker.calibration.sensitivity import CalibrationError
from control_worker.calibration.stop_records import StopCounter
from control_worker.calibration.verification import HeldOutResult, VerificationResult
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner

LIMIT_MARGIN = 0.95        # designed poses keep within this share of the limit bands
HELD_OUT_WORKSPACE = 0.5   # held-out poses within this share of the Table 3.1 capacity
HELD_OUT_STROKES = 0.8     # ... and of the stroke limits
HELD_OUT_SEED = 10_000     # held-out poses come from seed + this, never the design's stream
# The runner's kinematics see the updated model's strokes at poses off the commanded ones by
# the correction (1 mm of initial length is ~7 mrad of platform rotation on the 1/5th box):
# the held-out poses keep clear of the bands by more than the identification's poses.
HELD_OUT_LIMIT_MARGIN = 0.8
HELD_OUT_DRAWS = 50        # batches of 4n random poses tried before the bands are called too tight


def within_limits(runner: StepRunner, poses, margin: float = LIMIT_MARGIN) -> np.ndarray:
    """Mask of the ``poses`` (n, 6) whose pose and nominal strokes keep within ``margin``
    of the runner's displacement and stroke bands."""
    poses = np.atleast_2d(np.asarray(poses, dtype=float))
    strokes = runner.kinematics.inverse_many(poses)
    inside = np.ones(len(poses), dtype=bool)
    for band, values in ((runner.limits.displacement, poses), (runner.limits.stroke, strokes)):
        centre, half = (band.upper + band.lower) / 2.0, (band.upper - band.lower) / 2.0
        inside &= np.all(np.abs(values - centre) <= margin * half, axis=1)
    return inside


def held_out_poses(runner: StepRunner, count: int, seed: int) -> np.ndarray:
    """``count`` combined poses within the limits, from ``seed`` + ``HELD_OUT_SEED``, (count, 6)."""
    rng = np.random.default_rng(seed + HELD_OUT_SEED)
    kin = runner.kinematics
    chosen: list[np.ndarray] = []
    for _ in range(HELD_OUT_DRAWS):
        trial = random_poses(kin.geometry, 4 * count, rng, HELD_OUT_WORKSPACE, HELD_OUT_STROKES,
                             kin.control_point_m)
        chosen.extend(trial[within_limits(runner, trial, HELD_OUT_LIMIT_MARGIN)])
        if len(chosen) >= count:
            return np.array(chosen[:count])
    raise CalibrationError(f"the limit bands leave too few verification poses ({len(chosen)} of {count} in "
                           f"{HELD_OUT_DRAWS} draws): widen them or verify fewer poses")


def verification_targets(amplitudes: np.ndarray, held_out: np.ndarray) -> np.ndarray:
    """Every pose a verification visits: zero, ±a_i, the held-out poses, (13 + n, 6)."""
    singles = np.concatenate((np.diag(amplitudes), -np.diag(amplitudes)))
    return np.concatenate((np.zeros((1, 6)), singles, held_out))


def check_verification(runner: StepRunner, model: BoxModel, amplitudes, held_out) -> None:
    """Refuse (:class:`LimitViolation`), before any motion, a verification beyond the limits:
    its strokes, and the poses the runner's kinematics will see at them."""
    poses = verification_targets(np.asarray(amplitudes), np.asarray(held_out))
    commands = model.commands_for(poses)
    seen = [runner.kinematics.forward(c, guess=p) for c, p in zip(commands, poses)]
    runner.limits.check_path(seen, commands, runner.time_s)


def verification_requests(runner: StepRunner, model: BoxModel, amplitudes, capacity, held_out,
                          settings: RampHoldSettings, samples: int, counter: StopCounter,
                          phase: str) -> Generator:
    """Single-axis moves and held-out poses on ``model`` as requests; returns the
    (:class:`VerificationResult`, :class:`HeldOutResult`). The box ends at the zero pose."""
    amplitudes, held_out = np.asarray(amplitudes, dtype=float), np.asarray(held_out, dtype=float)

    def at(pose) -> Generator:
        result = yield from move_requests(runner, model.commands_for(pose)[0], settings, cartesian=False)
        stop = reading(*(yield ("read", samples)))
        yield counter.record(result, stop, phase)
        return model.to_box(stop.pose)

    zero = np.zeros(6)
    before = yield from at(zero)
    displacements = np.empty((6, 2, 6))
    for i in range(6):
        stops = []
        for sign in (1.0, -1.0):
            target = zero.copy()
            target[i] = sign * amplitudes[i]
            stops.append((yield from at(target)))
        after = yield from at(zero)
        displacements[i] = np.array(stops) - (before + after) / 2.0
        before = after
    held = np.empty_like(held_out)
    for k, pose in enumerate(held_out):
        stop = yield from at(pose)
        after = yield from at(zero)
        held[k] = stop - (before + after) / 2.0
        before = after
    return VerificationResult(amplitudes, np.asarray(capacity), displacements), HeldOutResult(
        held_out, held, np.asarray(capacity))
