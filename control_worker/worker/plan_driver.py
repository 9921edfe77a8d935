"""Plans advanced by the worker's loop: each request a plan yields is started on the
controller once it is free, and what it produced is sent back (see ``plans``)."""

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
        if self.plan is None or runner.activity is not None:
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
                    self._ended.append(request[1])      # journaled once this tick is published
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
                if kind == "step":
                    runner.start_step(request[1], request[2])
                elif kind == "stroke-step":
                    runner.start_stroke_step(request[1], request[2])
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

    def _start_plan(self, name: str, plan) -> dict:
        self.plan, self.plan_name, self._pending, self.progress = plan, name, None, None
        self._record_wall_from = time.monotonic()
        self._advance_plan(starting=True)
        # "time" is this tick's: a snapshot published at or after it shows the plan running
        # (or already ended); "interruptions" changes if the plan is ended early.
        return {"started": name, "phase": self.phase, "time": self.runner.time_s,
                "interruptions": self.interruptions}

    def _plan_status(self) -> dict | None:
        """The running plan for ``status``: its name, the part it is at (``index`` of
        ``count`` rows or ramps, None for a plan without parts) and, for a function
        generator, its cycle (``cycle`` of ``cycles``, 1-based) and the seconds left."""
        if self.plan is None:
            return None
        out = {"name": self.plan_name, "progress": self.progress}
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

    def _journal_ended_early(self, activity, plan: str, reason: str) -> None:
        """A ramp-hold step that ``activity`` was (of plan ``plan``), ended early for ``reason``,
        goes to the journal (:class:`EndedEarly`) and is staged as the step's answer, both where
        the box was when it ended; anything else ended leaves no record."""
        if isinstance(getattr(activity, "step", None), RampHoldStep):
            ended = EndedEarly(activity, plan, reason, self.runner)
            self._stage_held(ended.result, averaged=False)
            self._ended.append(ended)

    def _record(self, result) -> None:
        ended_early = {}
        if isinstance(result, EndedEarly):
            ended_early = {"plan": result.plan, "ended_early": result.reason}
            result = result.result
        record = {**result.to_dict(), **ended_early}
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
    the step it would have been."""

    def __init__(self, activity, plan: str, reason: str, runner):
        self.plan, self.reason = plan, reason
        self.result = _ended_result(activity, runner)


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
