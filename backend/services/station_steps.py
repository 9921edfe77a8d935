"""Station steps: targets for several boxes, ramped together, ended when every box has.

A station step names a target for any set of the station's boxes, each in the box's own
control-point frame or in the station's (turned into the box's by its placement,
``control_worker.station.frame``). Every target is checked against its box's limits before
any box is sent anything (:func:`backend.services.remote_control.check_target`); then each
box gets its ``step`` with the same ``start_tick`` of the station clock (a margin
:data:`START_MARGIN_S` ahead, for the commands to reach every worker), so the ramps start
on the same tick, take the same ramp time (the configuration's, unless the step gives
its own) and hold together; the step ends when every box has ended its own. A box that
refuses its step or fails to end it makes the others hold (``cancel``) and the station
step is refused, naming the box.

Mixed mode across boxes: DOFs of any box in load control. The step iterates as the
report's mixed mode does (§5.3, Eqs. 5.7-5.18), over every box's six DOFs at once: a
directional ramp with the displacement DOFs at their targets and the load DOFs where they
are (Eqs. 5.7-5.8), then iterative ramps ũ_L ← ũ_L + K̃_LL⁻¹·(f̃ᵗ_L − f̃ᵐ_L) (Eq. 5.14,
G̃ and the increment's cap the boxes' mixed-mode settings) until every load DOF is within its
tolerance (Eq. 5.18), each ramp a station step of
displacement targets, each followed by a Broyden update of the 6N×6N stiffness K̃ from
the increments of the boxes' hold-averaged poses and loads (Eqs. 5.9-5.12, 5.15), so the
coupling between boxes, which no box's own K knows, is learnt as the iterations go. K̃
starts block-diagonal from each box's stiffness (measured, or its configuration's). A
step whose load DOFs need more than ``max_iterations`` ramps, or whose load command
would move further than ``max_step_displacement`` from where the step began (the boxes'
mixed-mode settings), ends with every box holding (:class:`StationStepRefused`): a
yielding specimen is not pushed across its stroke.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from backend.runtime.station import NoSuchBox
from backend.services import remote_control
from backend.services.remote_control import RemoteRefused
from control_worker.geometry import DOF_NAMES

log = logging.getLogger(__name__)

#: How far ahead of the present station tick a station step's ramps start, s: enough for
#: every box's command to arrive and be checked (a command takes ~1 ms; a loaded machine 50).
START_MARGIN_S = 0.25


class StationRefused(Exception):
    """A station request refused (nothing changed), e.g. a policy for the other boxes of a station of one."""


class StationStepRefused(StationRefused):
    """A station step that did not run, or ended holding; says which box and why."""




@dataclass
class BoxResult:
    measured: list[float]
    loads: list[float]
    averaged: bool
    converged: bool
    phase: str
    start_tick: int | None = None

    def to_dict(self) -> dict:
        return {"measured": self.measured, "loads": self.loads, "averaged": self.averaged,
                "converged": self.converged, "phase": self.phase, "start_tick": self.start_tick}


@dataclass
class StationStepResult:
    number: int
    boxes: dict[str, BoxResult]
    iterations: int = 0
    load_error: dict[str, list[float]] = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        return all(result.converged for result in self.boxes.values())

    def to_dict(self) -> dict:
        return {"station_step": self.number, "converged": self.converged, "iterations": self.iterations,
                "boxes": {box: result.to_dict() for box, result in self.boxes.items()},
                "load_error": self.load_error}


def box_targets(station, targets: dict[str, list[float]], frame: str) -> dict[str, np.ndarray]:
    """``targets`` per box in the boxes' own frames (``frame`` "box" or "station")."""
    if frame not in ("box", "station"):
        raise StationStepRefused("a station step's frame is 'box' or 'station'")
    if not targets:
        raise StationStepRefused("a station step names a target for at least one box")
    out = {}
    for box_id, target in targets.items():
        box = _box(station, box_id)
        values = np.asarray(target, dtype=float)
        if values.shape != (6,) or not np.all(np.isfinite(values)):
            raise StationStepRefused(f"box {box_id}: a target is six finite numbers (x, y, z, rx, ry, rz)")
        out[box_id] = box.frame.to_box(values) if frame == "station" else values
    return out


def _box(station, box_id: str):
    try:
        return station.box(box_id)
    except KeyError as exc:                 # the station's NoSuchBox, or a stand-in's KeyError
        raise NoSuchBox(str(exc.args[0])) from None


class StationSteps:
    """Runs the station's steps one at a time (``app.state.station_steps``)."""

    def __init__(self, state):
        self.state = state
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(3, thread_name_prefix="station-step")

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)

    @property
    def station(self):
        return self.state.station

    def run(self, targets: dict[str, list[float]], frame: str = "box",
            load_axes: dict[str, list[str]] | None = None, settings: dict | None = None,
            by: str = "the operator") -> StationStepResult:
        """One station step (mixed when ``load_axes`` names DOFs in load control)."""
        if not self._lock.acquire(blocking=False):
            raise StationStepRefused("a station step is already running; wait for it or hold")
        try:
            if frame == "station" and any(load_axes.values() if load_axes else ()):
                raise StationStepRefused("DOFs in load control are given in each box's own frame (frame 'box'): "
                                         "a station-frame load would spread over a turned box's displacement DOFs")
            wanted = box_targets(self.station, targets, frame)
            axes = self._load_axes(load_axes or {}, wanted)
            for box_id, target in wanted.items():
                modes = ["load" if name in axes.get(box_id, ()) else "displacement" for name in DOF_NAMES]
                try:
                    remote_control.check_target(self.station.view(self.state, box_id), target.tolist(), modes)
                except RemoteRefused as exc:
                    raise StationStepRefused(f"box {box_id}: {exc}; nothing moved") from None
            self.station.steps += 1
            number = self.station.steps
            if not any(axes.values()):
                return self._ramp_together(number, {b: t.tolist() for b, t in wanted.items()}, settings, by)
            return self._mixed(number, wanted, axes, settings, by)
        finally:
            self._lock.release()

    @staticmethod
    def _load_axes(load_axes: dict[str, list[str]], wanted: dict[str, np.ndarray]) -> dict[str, list[str]]:
        for box_id, names in load_axes.items():
            if box_id not in wanted:
                raise StationStepRefused(f"box {box_id}: load control needs the box's target (its loads)")
            unknown = [name for name in names if name not in DOF_NAMES]
            if unknown:
                raise StationStepRefused(f"box {box_id}: unknown DOF(s) {', '.join(unknown)}; "
                                         f"use {', '.join(DOF_NAMES)}")
        return {box_id: list(names) for box_id, names in load_axes.items()}

    # ---- one ramp on every box ------------------------------------------------------------
    def _ramp_together(self, number: int, targets: dict[str, list[float]], settings: dict | None,
                       by: str) -> StationStepResult:
        """Every box's step, started on one tick of the station clock; ended when all have."""
        station = self.station
        now = station.tick_now()
        start_tick = None if now is None else now + int(round(START_MARGIN_S * self.state.settings.worker_rate_hz))
        failed = threading.Event()
        reasons: dict[str, str] = {}

        def one(box_id: str) -> BoxResult:
            params = {"target": targets[box_id], "load_axes": [], "station_step": number}
            if start_tick is not None:
                params["start_tick"] = start_tick
            if settings is not None:
                params["settings"] = settings
            view = station.view(self.state, box_id)
            try:
                answer = remote_control.step_until_ended(
                    view, params, lambda: "another box of the station step failed" if failed.is_set() else None,
                    by=f"{by} (station step {number})",
                    starts_at_s=0.0 if start_tick is None else start_tick / self.state.settings.worker_rate_hz)
            except RemoteRefused as exc:
                reasons[box_id] = str(exc)
                failed.set()
                raise
            if not answer["converged"]:
                reasons[box_id] = f"ended without converging ({answer['phase']})"
                failed.set()
            return BoxResult(answer["measured"], answer["loads"], answer["averaged"], answer["converged"],
                             answer["phase"], start_tick)

        futures = {box_id: self._pool.submit(one, box_id) for box_id in targets}
        results: dict[str, BoxResult] = {}
        for box_id, future in futures.items():
            try:
                results[box_id] = future.result()
            except RemoteRefused:
                pass
        if failed.is_set():
            self._hold_all(f"station step {number}: " + "; ".join(f"box {b}: {r}" for b, r in sorted(reasons.items())),
                           by)
            raise StationStepRefused("; ".join(f"box {b}: {r}" for b, r in sorted(reasons.items()))
                                     + "; every box holds")
        return StationStepResult(number, results)

    def _hold_all(self, reason: str, by: str) -> None:
        for box_id in self.station.ids:
            remote_control.hold_worker(self.station.view(self.state, box_id), reason, by)

    # ---- mixed mode over every box (Eqs. 5.7-5.18) ---------------------------------------------
    def _mixed(self, number: int, wanted: dict[str, np.ndarray], axes: dict[str, list[str]],
               settings: dict | None, by: str) -> StationStepResult:
        order = list(wanted)
        mixed = [self.station.box(b).worker_config.mixed_mode for b in order]
        per_dof = lambda name: np.concatenate([np.asarray(getattr(m, name), dtype=float) for m in mixed])  # noqa: E731
        target = np.concatenate([wanted[b] for b in order])
        loaded = np.zeros(6 * len(order), dtype=bool)
        for k, box_id in enumerate(order):
            for name in axes.get(box_id, ()):
                loaded[6 * k + DOF_NAMES.index(name)] = True
        tolerance, gain, cap = per_dof("load_tolerance"), per_dof("gain"), per_dof("max_increment")
        travel_bound, noise = per_dof("max_step_displacement"), per_dof("noise_floor")
        max_iterations = min(m.max_iterations for m in mixed)
        ramps = [settings or mixed[0].directional.model_dump(mode="json"),
                 settings or mixed[0].iterative.model_dump(mode="json")]
        stiffness = self._starting_stiffness(order)
        pose, loads = self._measured(order)
        command = np.concatenate([self._present_target(b) for b in order])
        start_command = command.copy()
        # Eqs. 5.7-5.8: the displacement DOFs to their targets, the load DOFs held at their command.
        command = np.where(loaded, command, target)
        for iteration in range(max_iterations + 1):
            result = self._ramp_together(number, self._split(order, command), ramps[min(iteration, 1)], by)
            new_pose = np.concatenate([result.boxes[b].measured for b in order])
            new_loads = np.concatenate([result.boxes[b].loads for b in order])
            stiffness = broyden(stiffness, new_pose - pose, new_loads - loads, noise)   # Eqs. 5.12, 5.15
            pose, loads = new_pose, new_loads
            error = np.where(loaded, target - loads, 0.0)
            if np.all(np.abs(error[loaded]) <= tolerance[loaded]):                     # Eq. 5.18
                result.iterations = iteration
                result.load_error = self._split(order, error)
                return result
            if iteration == max_iterations:
                break
            # Eq. 5.14: ũ_L ← ũ_L + G̃·K̃_LL⁻¹·(f̃ᵗ − f̃ᵐ), each increment within max_increment.
            try:
                increment = np.linalg.solve(stiffness[np.ix_(loaded, loaded)], error[loaded])
            except np.linalg.LinAlgError:
                self._hold_all(f"station step {number}: the stiffness K̃_LL is singular", by)
                raise StationStepRefused("the load DOFs' stiffness K̃_LL is singular; every box holds") from None
            increment = np.clip(gain[loaded] * increment, -cap[loaded], cap[loaded])
            command = command.copy()
            command[loaded] += increment
            if np.any(np.abs(command - start_command)[loaded] > travel_bound[loaded]):
                self._hold_all(f"station step {number}: a load DOF's command beyond max_step_displacement", by)
                raise StationStepRefused("a load DOF's command would move beyond max_step_displacement in this "
                                         "step: the specimen may be yielding; every box holds")
        self._hold_all(f"station step {number}: the loads not reached in {max_iterations} iterative ramps", by)
        raise StationStepRefused(f"the loads were not reached in {max_iterations} iterative ramps; every box holds")

    @staticmethod
    def _split(order: list[str], values: np.ndarray) -> dict[str, list[float]]:
        return {b: values[6 * k:6 * k + 6].tolist() for k, b in enumerate(order)}

    def _present_target(self, box_id: str) -> np.ndarray:
        return np.asarray(remote_control.present_target(self.station.view(self.state, box_id)), dtype=float)

    def _measured(self, order: list[str]) -> tuple[np.ndarray, np.ndarray]:
        poses, loads = [], []
        for box_id in order:
            pose, load, _ = remote_control.measured(self.station.view(self.state, box_id))
            poses.append(pose)
            loads.append(load)
        return np.concatenate(poses), np.concatenate(loads)

    def _starting_stiffness(self, order: list[str]) -> np.ndarray:
        """K̃ to start from: each box's own stiffness on the diagonal (the coupling is learnt)."""
        n = 6 * len(order)
        stiffness = np.zeros((n, n))
        for k, box_id in enumerate(order):
            try:
                block = remote_control.stiffness(self.station.view(self.state, box_id))
            except RemoteRefused as exc:
                raise StationStepRefused(f"box {box_id}: {exc}") from None
            stiffness[6 * k:6 * k + 6, 6 * k:6 * k + 6] = block
        return stiffness


def broyden(stiffness: np.ndarray, du: np.ndarray, df: np.ndarray, noise: np.ndarray) -> np.ndarray:
    """Broyden's rank-one update K̃ + (Δf − K̃Δu)Δuᵀ/(ΔuᵀΔu) (Eqs. 5.9-5.12), skipped when no
    DOF's increment is above its noise floor (the mixed-mode settings' ``noise_floor``)."""
    if not np.any(np.abs(du) > noise):
        return stiffness
    return stiffness + np.outer(df - stiffness @ du, du) / float(du @ du)
