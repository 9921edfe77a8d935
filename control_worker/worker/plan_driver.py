"""Plans advanced by the worker's loop: each request a plan yields is started on the
controller once it is free, and what it produced is sent back (see ``plans``).

A plan given a station tick to start on (``start_tick``) is advanced to its first
ramp when the command comes, and that ramp is checked there (bands, increments,
rated speed) and parked: the box holds where it is until the loop's station tick
reaches ``start_tick``, and the ramp starts at the top of that tick, before the
controller's tick, as a command handled in that tick would. Its records carry
``start_tick`` and ``ramp_started_tick`` (the tick the ramp began, None if the
plan ended before).
"""

from __future__ import annotations

import concurrent.futures
import math
import threading
import time

import numpy as np

from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import LoadRunaway, MixedStepResult
from control_worker.control.ramp_hold import RampHoldStep
from control_worker.control.step_runner import StepResult
from control_worker.kinematics import KinematicsError

# What ends a step or a plan but is the controller working as designed (a
# trip, a timeout, a pose out of reach): the command holds, the worker carries on.
STEP_ERRORS = (StepFault, KinematicsError)


class PlanDriver:
    """Starts, advances and records the running plan."""

    def _advance_plan(self, starting: bool = False) -> None:
        """Once the controller is free, hand the plan what its last request
        produced and start its next request. ``starting``: the command that
        started the plan is still waiting for its answer, so a refusal of the
        first request is raised to it instead of broadcast."""
        runner = self.runner
        if self.plan is None or runner.activity is not None or self._parked is not None:
            return
        if self._reading is not None:
            poses, strokes, samples = self._reading
            if len(poses) < samples:
                return
            sent, self._reading = (np.array(poses), np.array(strokes)), None
        elif self._computing is not None:
            if not self._computing.done():
                return
            future, self._computing = self._computing, None
            try:
                sent = future.result()
            except (ValueError, RuntimeError) as exc:       # e.g. a CalibrationError: nothing identified
                self._abort("", f"plan {self.plan_name} stopped: {exc}")
                return
        else:
            sent = runner.last_result if self._pending in ("step", "stroke-step") else None
        self._pending = None
        while self.plan is not None:
            try:
                request = self.plan.send(sent)
            except StopIteration as done:
                if self.plan_name == "calibrate":
                    self.calibration = done.value
                elif self.plan_name == "measure_stiffness":
                    self._adopt_stiffness(done.value)
                self.channel.broadcast("plan-done", {"plan": self.plan_name})
                self.plan, self.plan_name, self.progress = None, "", None
                self._clear_start()
                return
            except LoadRunaway as exc:
                # A yielding specimen or a load that no longer closes: a fault the operator
                # resets, the box held where the pistons are (toward less load under the P
                # loop's residual), never left at a command a load loop was still pushing.
                self._abort("fault", str(exc))
                self.runner.hold_measured()
                return
            except STEP_ERRORS as exc:
                self._abort("", str(exc))
                return
            kind = request[0]
            try:
                if kind == "record":
                    self._ended.append((request[1], dict(self._plan_ticks)))   # journaled once published
                    if isinstance(request[1], (StepResult, MixedStepResult)):
                        self._stage_held(request[1])    # published with this tick
                    sent = None
                    continue
                if kind == "iteration":
                    self.iteration, sent = request[1], None
                    continue
                if kind == "progress":
                    self.progress, sent = {"index": request[1], "count": request[2], "of": request[3]}, None
                    continue
                if kind == "read":
                    self._reading, self._pending = ([], [], request[1]), kind
                    return
                if kind == "compute":
                    self._computing, self._pending = _compute(request[1]), kind
                    return
                if kind == "step" and self._start_at is not None and self._plan_ticks["ramp_started_tick"] is None:
                    self._park(request)
                elif kind == "step":
                    runner.start_step(request[1], request[2])
                elif kind == "stroke-step":
                    runner.start_stroke_step(request[1], request[2])
                elif kind == "trajectory":
                    runner.start_trajectory(request[1])
                else:
                    runner.start_function(request[1])
            except (ValueError, RuntimeError) as exc:
                if starting:
                    self.plan, self.plan_name = None, ""
                    raise
                self._abort("", f"plan {self.plan_name} stopped: {exc}")
                return
            self._pending = kind
            return

    def _start_plan(self, name: str, plan, start_tick: int | None = None, station_step: int | None = None) -> dict:
        """Start ``plan`` now, or (``start_tick``) its first ramp on that station tick;
        ``station_step``: the station step it is part of, in its records."""
        self.plan, self.plan_name, self._pending, self.progress = plan, name, None, None
        self._start_at = start_tick
        self._plan_ticks = {} if start_tick is None else {"start_tick": start_tick, "ramp_started_tick": None}
        if station_step is not None:
            self._plan_ticks["station_step"] = station_step
        self._record_wall_from = time.monotonic()
        try:
            self._advance_plan(starting=True)
        except BaseException:
            self._clear_start()
            raise
        # "time" is this tick's: a snapshot published at or after it shows the plan running
        # (or already ended); "interruptions" changes if the plan is ended early.
        return {"started": name, "phase": self.phase, "time": self.runner.time_s,
                "interruptions": self.interruptions, **self._plan_ticks}

    def _park(self, request: tuple) -> None:
        """Check the plan's first ramp as it will run from here (the limits, the increments,
        the rated speed: a refusal goes to the command), then park it for its start tick."""
        self.runner.check_steps([request[1]], request[2])
        self._parked = request

    def _start_if_due(self) -> None:
        """At the top of a tick (before the controller's): start the parked ramp once the
        station tick has reached its start tick."""
        parked = self._parked
        if parked is None or self.station_tick < self._start_at:
            return
        self._parked = None
        self._plan_ticks["ramp_started_tick"] = self.station_tick
        try:
            self.runner.start_step(parked[1], parked[2])
        except (ValueError, RuntimeError) as exc:
            self._abort("", f"plan {self.plan_name} stopped at its start tick {self._start_at}: {exc}")
            return
        self._pending = "step"

    def _end_parked(self, reason: str) -> None:
        """A plan ended before its start tick: its ramp is journaled as ended early (it never
        moved), where the box holds."""
        parked, plan = self._parked, self.plan_name
        if parked is not None:
            ended = EndedEarly(None, plan, reason, self.runner, target=parked[1])
            self._stage_held(ended.result, averaged=False)
            self._ended.append((ended, dict(self._plan_ticks)))
        self._clear_start()

    def _clear_start(self) -> None:
        self._parked, self._start_at, self._plan_ticks = None, None, {}

    def _plan_status(self) -> dict | None:
        """The running plan for ``status``: its name, the part it is at (``index`` of
        ``count`` rows or ramps, None for a plan without parts) and, for a function
        generator, its cycle (``cycle`` of ``cycles``, 1-based) and the seconds left."""
        if self.plan is None:
            return None
        out = {"name": self.plan_name, "progress": self.progress, **self._plan_ticks}
        generator = getattr(self.runner.activity, "generator", None)
        if generator is not None:
            settings = generator.settings
            elapsed = max(0.0, self.runner.time_s - generator.start_time_s)
            cycles = math.ceil(settings.cycles)
            out["function"] = {"cycle": min(cycles, int(elapsed * settings.frequency_hz) + 1)
                               if settings.shape != "sweep" else None,
                               "cycles": cycles if settings.shape != "sweep" else None,
                               "time_left_s": max(0.0, settings.duration_s - elapsed)}
        return out

    def _stage_held(self, result, averaged: bool = True) -> None:
        """Stage a recorded step's pose and loads (the ``measured`` and ``loads`` its record
        holds: the hold's averages, Eq. 5.6, or where a step ended early held, ``averaged``
        False) and this tick's time: what a remote step is answered with. A step's records
        only (a calibration's stops and a stiffness probe are not a step's answer)."""
        values = self.shm.values
        values["held_displacement"][0] = result.measured
        values["held_load"][0] = result.loads
        values["held_time"][0] = self.runner.time_s
        values["held_averaged"][0] = int(averaged)

    def _journal_ended_early(self, activity, plan: str, reason: str, ticks: dict) -> None:
        """A ramp-hold step that ``activity`` was (of plan ``plan``, its start ``ticks``), ended
        early for ``reason``, goes to the journal (:class:`EndedEarly`) and is staged as the
        step's answer, both where the box was when it ended; anything else ended leaves no record."""
        if isinstance(getattr(activity, "step", None), RampHoldStep):
            ended = EndedEarly(activity, plan, reason, self.runner)
            self._stage_held(ended.result, averaged=False)
            self._ended.append((ended, ticks))

    def _record(self, result, ticks: dict) -> None:
        """Journal ``result`` (with its plan's start ``ticks``, if it had any)."""
        ended_early = {}
        if isinstance(result, EndedEarly):
            ended_early = {"plan": result.plan, "ended_early": result.reason}
            result = result.result
        record = {**result.to_dict(), **ended_early, **ticks}
        record.setdefault("kind", "mixed-step" if hasattr(result, "modes") else "step")
        record["kinematic_jacobian"] = self.runner.kinematics.jacobian(result.measured).tolist()
        record["time"] = self.runner.time_s
        # The wall-clock time this step took, s: from the tick its plan started (or the plan's
        # record before) to this tick. On the virtual clock it is the loop's computing time:
        # what a per-step overhead measurement subtracts (`lbcb-om bench --only gateway`).
        now = time.monotonic()
        record["wall_s"], self._record_wall_from = now - self._record_wall_from, now
        record["timing"] = {"late_ticks": self.timing.late_ticks, "overruns": self.timing.overruns,
                            "max_lateness_s": self.timing.max_lateness_s}
        self._journaler.put(record)


class EndedEarly:
    """A ramp-hold step ended before its end (a cancel), journaled as a step that did not
    converge once the tick it ended in is published: its target, where the box held (the
    pose, loads, strokes and forces measured when it ended, what a remote step ended early
    is answered with: there was no hold to average), the command held, and why. Numbered as
    the step it would have been. ``activity`` None: a ramp to ``target`` that never started
    (ended before its start tick)."""

    def __init__(self, activity, plan: str, reason: str, runner, target=None):
        self.plan, self.reason = plan, reason
        self.result = _ended_result(activity, runner) if activity is not None else _unstarted_result(target, runner)


def _ended_result(activity, runner) -> StepResult:
    """The :class:`StepResult` of ramp-hold step ``activity`` ended now, where the box is."""
    step = activity.step
    strokes, forces, pose, loads = runner.measured
    return StepResult(
        step=runner.step_count + 1, target=np.array(activity.target), target_strokes=np.array(activity.strokes),
        measured=np.array(pose), loads=np.array(loads), strokes=np.array(strokes), forces=np.array(forces),
        commands=np.array(runner.command), iterations=step.iterations, converged=False,
        convergence_time_s=step.convergence_time_s, duration_s=runner.time_s - activity.started_s,
        events=list(activity.events))


def _unstarted_result(target, runner) -> StepResult:
    """The :class:`StepResult` of a ramp to ``target`` ended before it started, where the box is."""
    strokes, forces, pose, loads = runner.measured
    return StepResult(
        step=runner.step_count + 1, target=np.array(target), target_strokes=runner.kinematics.inverse(target),
        measured=np.array(pose), loads=np.array(loads), strokes=np.array(strokes), forces=np.array(forces),
        commands=np.array(runner.command), iterations=0, converged=False, convergence_time_s=0.0,
        duration_s=0.0)


def _compute(function) -> concurrent.futures.Future:
    """Run a plan's ``("compute", function)`` on a thread of its own, off the control loop."""
    future: concurrent.futures.Future = concurrent.futures.Future()

    def work() -> None:
        try:
            future.set_result(function())
        except BaseException as exc:  # noqa: BLE001 - handed to the loop, which aborts the plan or faults
            future.set_exception(exc)

    threading.Thread(target=work, daemon=True, name="worker-plan-compute").start()
    return future
