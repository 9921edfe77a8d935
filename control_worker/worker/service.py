"""The control worker: the fixed-rate loop that owns the box (DESIGN §2).

Every tick: wait for the clock → take queued commands → watchdog → advance the
running plan → controller tick (DAQ read, kinematics, limits, the activity's
command, DAQ write) → plant (simulated box, virtual clock or in-process) →
publish the state to shared memory and append a sample → timing. E-stop and
heartbeats arrive on the channel's reading thread and act at once. Completed
steps go to the durable journal on a writer thread (an fsync can take tens of
milliseconds: never inside a tick) and are pushed to the backend as events;
the same thread records the backend's acknowledgements.

Nothing that goes wrong inside a tick ends the process: a reading that is not
a number, a plant that died, a bug in a plan, a journal that cannot write —
each is a *fault*: the plan and the activity end where they are (the command
holds), the phase is "fault", one ``abort`` event and one log line say why,
and nothing moves again until ``fault_reset``.
"""

from __future__ import annotations

import collections
import concurrent.futures
import gc
import json
import logging
import os
import queue
import re
import threading
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field, ValidationError

from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.calibration.csv_import import apply_import, full_import
from control_worker.calibration.full import FullCalibrationSettings
from control_worker.calibration.plan import (VerificationSettings, computation, full_calibration,
                                             full_stroke_stops, gains_in_use, lengths_calibration, stroke_stops)
from control_worker.calibration.procedure import CalibrationSettings
from control_worker.calibration.simulated_truth import simulated_parameters
from control_worker.control.faults import StepFault
from control_worker.control.function_generator import FunctionSettings
from control_worker.control.mixed_mode import MixedModeController, parse_modes
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import ControllerBusy, ControllerStopped, PressureInterlock, StepRunner
from control_worker.control.stiffness_probe import StiffnessMeasurement, StiffnessProbe, StiffnessProbeSettings
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.factory import build_daq
from control_worker.kinematics import Kinematics, KinematicsError, as_pose
from control_worker.limit_settings import describe_violations
from control_worker.limits import LimitViolation
from control_worker.worker import plans
from control_worker.worker.channel import Client, CommandChannel, Request
from control_worker.worker.clock import RealtimeClock, TimingStats, VirtualClock
from control_worker.worker.config import CalibratedGeometry, WorkerConfig
from control_worker.worker.journal import JournalError, StepJournal
from control_worker.worker.shared_state import PHASE_CODES, PHASES, SharedStateWriter

log = logging.getLogger(__name__)

PRESSURE_CODES = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}
# The signals _publish stages each tick, in its order ("wall_time": a clock the
# backend shares, for telemetry latency).
_TICK_SIGNALS = ("time", "wall_time", "step", "substep", "iteration", "phase", "actuator_command",
                 "stroke", "force", "servo_error", "cartesian_target", "cartesian_command",
                 "measured_displacement", "measured_load", "pressure_state", "limit_state", "period_s",
                 "compute_s", "lateness_s", "overruns", "late_ticks", "max_lateness_s", "interruptions")
_NO_PARAMS = frozenset({"status", "auto_balance", "fault_reset", "cancel", "shutdown", "reset_timing",
                        "attach_specimen", "calibration_status", "calibration_reject", "stiffness_status"})
# What ends a step or a plan but is the controller working as designed (a
# trip, a timeout, a pose out of reach): the command holds, the worker carries on.
_STEP_ERRORS = (StepFault, KinematicsError)


class CommandError(RuntimeError):
    """A command refused: bad parameters, or unsafe in the present state."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code


_DEFERRED = object()        # a handler's result: the reply is sent later, by another thread


class _Journaler(threading.Thread):
    """The journal's one user: appends completed steps, records acknowledgements.

    Both need fsyncs (tens of ms), so both run here, never on the loop thread.
    A record is announced (``step`` event) only once it is on disk. When an
    append fails (disk full, I/O error) the record stays in memory, with every
    later one, ``failure`` says why, and nothing is written until
    :meth:`retry` (the worker's ``fault_reset``): no step is lost, none is
    written out of order.

    A new client gets the unacknowledged steps here too (:meth:`redeliver`),
    and live ones only after them, so every client sees the seqs in order.
    """

    def __init__(self, journal: StepJournal):
        super().__init__(daemon=True, name="worker-journal")
        self.journal = journal
        self.channel: CommandChannel | None = None      # set before start()
        self._work: queue.SimpleQueue[tuple | None] = queue.SimpleQueue()
        self._unwritten: collections.deque[dict] = collections.deque()
        self._listeners: set[Client] = set()            # clients past their redelivery
        self._unserved: list[Client] = []               # redeliveries the journal could not read yet
        self.failure = ""               # why the last append failed ("" when all is written)

    @property
    def unwritten(self) -> int:
        """Completed steps held in memory, not yet on disk."""
        return len(self._unwritten)

    def put(self, record: dict) -> None:
        self._work.put(("record", record))

    def acknowledge(self, request: Request, up_to: int) -> None:
        """Record the backend's acknowledgement, then reply to ``request``."""
        self._work.put(("ack", request, up_to))

    def redeliver(self, client: Client) -> None:
        """Send ``client`` every unacknowledged step, then the live ones."""
        self._work.put(("redeliver", client))

    def retry(self) -> None:
        """Write the records kept in memory again (after the operator's reset).

        ``failure`` is cleared at once, so the loop does not take the old
        failure for a new one; a retry that fails sets it again.
        """
        self.failure = ""
        self._work.put(("retry",))

    def stop(self) -> None:
        self._work.put(None)

    def run(self) -> None:
        while (work := self._work.get()) is not None:
            try:
                self._do(work)
            except Exception as exc:  # noqa: BLE001 - the thread must not die: a fault, retried at reset
                self.failure = f"the step journal thread failed: {exc!r}"
                log.exception("%s", self.failure)

    def _do(self, work: tuple) -> None:
        if work[0] == "record":
            self._unwritten.append(work[1])
        elif work[0] == "ack":
            self._ack(*work[1:])
        elif work[0] == "redeliver":
            self._redeliver(work[1])
        elif not self.journal.usable:           # a retry, after a failure only reopening clears
            self._reopen()
        if not self.failure:
            self._write_unwritten()

    def _write_unwritten(self) -> None:
        while self._unwritten:
            record = self._unwritten[0]
            try:
                seq = self.journal.append(record)
            except (OSError, JournalError) as exc:
                self.failure = f"the step journal cannot write: {exc}"
                log.error("%s; %d step(s) kept in memory until fault_reset", self.failure,
                          len(self._unwritten))
                return
            self._unwritten.popleft()
            self._announce(seq, record)

    def _reopen(self) -> None:
        """Open the journal again; a record whose failed append reached the disk
        after all is taken as written (announced, not appended twice)."""
        before = self.journal.last_seq
        try:
            self.journal = self.journal.reopen()
        except (OSError, JournalError) as exc:
            self.failure = f"the step journal cannot be reopened: {exc}"
            log.error("%s", self.failure)
            return
        for seq in range(before + 1, self.journal.last_seq + 1):
            self._announce(seq, self._unwritten.popleft())
        unserved, self._unserved = self._unserved, []
        for client in unserved:
            self._redeliver(client)

    def _announce(self, seq: int, record: dict) -> None:
        self._listeners = {client for client in self._listeners if client.alive}
        for client in self._listeners:
            client.send({"event": "step", "data": {"seq": seq, "record": record}})

    def _redeliver(self, client: Client) -> None:
        try:
            entries = self.journal.unacknowledged()
        except (OSError, JournalError) as exc:
            log.error("cannot redeliver the unacknowledged steps yet (after fault_reset): %s", exc)
            self._unserved.append(client)
            return
        for entry in entries:
            client.send({"event": "step", "data": {"seq": entry["seq"], "record": entry["record"],
                                                   "redelivered": True}})
        self._listeners.add(client)

    def _ack(self, request: Request, up_to: int) -> None:
        try:
            self.journal.acknowledge(up_to)
        except ValueError as exc:
            self.channel.reply(request, error=CommandError("invalid-params", str(exc)))
        except (OSError, JournalError) as exc:
            self.channel.reply(request, error=CommandError("journal", f"acknowledgement not recorded: {exc}"))
        else:
            self.channel.reply(request, result={"acked_seq": self.journal.acked_seq})


#: Longest an idle virtual-clock loop blocks at each tick for a command, s (see Worker.run).
IDLE_WAIT_S = 0.0002


class Worker:
    """One box's control worker.

    Parameters
    ----------
    config : WorkerConfig
    socket_path, shm_name, journal_dir :
        Where the command channel listens, the shared-memory segment's name, and
        the journal directory.
    clock : {"realtime", "virtual"}
    rate_hz : float
    daq : Daq, optional
        Defaults to the DAQ :func:`~control_worker.hardware.factory.build_daq` builds
        from ``config.hardware`` for ``clock`` (a plant in its own process needs
        the link ``python -m control_worker`` names: pass that DAQ).
    """

    def __init__(self, config: WorkerConfig, socket_path: str, shm_name: str, journal_dir: Path,
                 clock: str = "realtime", rate_hz: float = 1000.0, daq=None):
        self.config = config
        self.clock = RealtimeClock(rate_hz) if clock == "realtime" else VirtualClock(rate_hz)
        self.realtime = clock == "realtime"
        self.daq = build_daq(config.hardware, rate_hz, clock=clock) if daq is None else daq
        self.runner = StepRunner(self._controller_daq(config), Kinematics(config.geometry(), config.control_point_m),
                                 config.limit_settings().build(preset(config.hardware.preset)), config.ramp_hold)
        self.timing = TimingStats()
        self.plan = None
        self.plan_name = ""
        self._record_wall_from = time.monotonic()   # where the next record's wall_s starts
        self._ended: list = []          # results of steps ended in this tick, not yet journaled
        self._pending: str | None = None
        self._reading: tuple[list, list, int] | None = None     # a "read" request: poses, strokes, samples
        self._computing: concurrent.futures.Future | None = None   # a "compute" request, on its own thread
        self.calibration: dict | None = None     # the finished calibration awaiting an admin, or None
        self.iteration = 0              # iterative ramp of the running mixed-mode step (0: none)
        self.mixed: MixedModeController | None = None
        # The last usable measure_stiffness result: the K mixed mode starts from (N/m, N·m/rad, ...)
        self.measured_stiffness: np.ndarray | None = None
        self.stiffness_measurement: dict | None = None      # the last measurement's record, usable or not
        self.interruptions = 0          # plans and steps ended before their end (abort, cancel, fault)
        self.fault = ""
        self.fault_reason = ""          # why the worker is in "fault" (status shows it)
        self.estop = False
        self.running = True             # cleared by shutdown or a signal, also before run()
        self._last_heartbeat = time.monotonic()
        self._heartbeat_seen = False
        self._watchdog_tripped = False
        self._journaler = _Journaler(StepJournal(Path(journal_dir)))
        self.playlist_dir = Path(journal_dir).parent / "playlists"     # beside the journal, in the data folder
        self.channel = CommandChannel(socket_path, {"estop": self._on_estop, "heartbeat": self._on_heartbeat,
                                                    "ping": lambda r: "pong"},
                                      on_connect=self._journaler.redeliver)
        self._journaler.channel = self.channel
        self._journaler.start()
        self.shm = SharedStateWriter.create(shm_name, boxes=1)
        self._tick_index = self.shm.staging_index(_TICK_SIGNALS)
        self._handlers = {
            "status": self._status, "load_config": self._load_config, "auto_balance": self._auto_balance,
            "pressure": self._pressure, "fault_reset": self._fault_reset, "jog": self._jog,
            "move": self._move, "step": self._step, "function": self._function,
            "playlist": self._playlist, "cancel": self._cancel, "ack": self._ack,
            "shutdown": self._shutdown, "reset_timing": self._reset_timing,
            "attach_specimen": self._attach_specimen, "calibrate": self._calibrate,
            "calibration_status": self._calibration_status, "calibration_reject": self._calibration_reject,
            "calibration_import": self._calibration_import,
            "measure_stiffness": self._measure_stiffness, "stiffness_status": self._stiffness_status,
        }

    # ---- immediate (reading thread) ---------------------------------------------------
    def _on_estop(self, request: Request) -> dict:
        self.daq.emergency_stop()           # hydraulics off now, not at the next tick
        self.runner.balanced = False        # pressure off: a new safe start is needed
        self.estop = True
        return {"estop": True}

    def _on_heartbeat(self, request: Request) -> dict:
        self._last_heartbeat = time.monotonic()
        self._heartbeat_seen = True
        return {"time": self.runner.time_s}

    # ---- the loop --------------------------------------------------------------------
    def run(self, seconds: float | None = None) -> None:
        """Run until ``shutdown`` (or for ``seconds`` of loop time)."""
        gc.collect()
        gc.freeze()                      # start-up objects out of the collector's sight
        gc.disable()                     # and the collector out of the tick
        next_gc = 0.0
        try:
            while self.running:
                tick_s, period_s, lateness_s, overrun = self.clock.wait()
                start = time.perf_counter()
                self._tick(tick_s)
                compute_s = time.perf_counter() - start
                self.timing.record(period_s, compute_s, lateness_s, self.clock.period_s, overrun)
                if seconds is not None and tick_s >= seconds:
                    break
                if not self.realtime and self.plan is None and self.runner.activity is None:
                    # An idle virtual loop blocks at every tick until a command comes or
                    # IDLE_WAIT_S passed: the command and journal threads get the GIL at
                    # once (they waited the interpreter's switch interval behind a loop
                    # that never sleeps), and idle time runs at ~4× real time instead of
                    # flat out (three idle servers in one test session took a core and a
                    # half). While something moves it runs flat out.
                    self.channel.wait_for_requests(IDLE_WAIT_S)
                if tick_s >= next_gc and compute_s < 0.3 * self.clock.period_s:
                    gc.collect(0)        # the young generation, in this tick's slack
                    next_gc = tick_s + 1.0
        finally:
            gc.enable()

    def _tick(self, tick_s: float) -> None:
        runner = self.runner
        runner.time_s = tick_s
        for request in self.channel.drain():
            self._handle(request)
        try:
            self._control(tick_s)
        except Exception as exc:  # noqa: BLE001 - whatever fails in a tick is a fault, never the end
            self._fault(f"tick failed: {exc!r}", exc)
        try:
            self._publish(tick_s)
        except Exception as exc:  # noqa: BLE001
            self._fault(f"publishing the state failed: {exc!r}", exc)
        # The steps that ended in this tick go to the journal after the tick is published: the
        # journal thread, woken by a record, took the GIL from the rest of the tick (the plant's
        # answer), and a step's end reached the shared memory ~0.4 ms later.
        while self._ended:
            try:
                self._record(self._ended.pop(0))
            except Exception as exc:  # noqa: BLE001
                self._fault(f"journaling a step failed: {exc!r}", exc)

    def _control(self, tick_s: float) -> None:
        """The tick's control work (after the commands): any exception is a fault."""
        runner = self.runner
        if self.estop and self.fault != "e-stop":
            self._abort("e-stop", "emergency stop")
        if self._journaler.failure and not self.fault:
            self._fault(self._journaler.failure)
        self._watchdog()
        try:
            runner.tick()
        except _STEP_ERRORS as exc:
            self._abort("fault" if runner.stopped else "", str(exc))
        # In the tick whose activity ended: a plan is never seen between two of
        # its requests (no "idle" in the middle of a mixed step or a playlist).
        self._advance_plan()
        if self.realtime:
            self.daq.advance_to(tick_s)
        else:
            self.daq.tick()
        if self._reading is not None:
            measure = self._external_instrument()
            self._reading[0].append(measure() if measure else (float("nan"),) * 6)
            self._reading[1].append(self.runner.daq.read_strokes())     # as the controller reads them

    def _fault(self, reason: str, exc: BaseException | None = None) -> None:
        """Hold and enter "fault": the first failure is logged and broadcast, the
        repeats of a failure that persists (a NaN every tick) only hold again.

        The pressure stays as it is (the action of a hold); a limit whose action
        is stop or hydraulics-off has already acted in the controller.
        """
        self._hold()
        if self.fault:
            return
        self.fault, self.fault_reason = "fault", reason
        log.error("fault, holding: %s", reason, exc_info=exc)
        self.channel.broadcast("abort", {"reason": reason, "fault": self.fault})

    def _watchdog(self) -> None:
        timeout = self.config.heartbeat_timeout_s
        if timeout <= 0:
            return
        stale = time.monotonic() - self._last_heartbeat > timeout
        if stale and not self._watchdog_tripped:
            self._watchdog_tripped = True
            if self.runner.activity is not None or self.plan is not None:
                self._abort("", "no backend heartbeat: holding position")
            self.channel.broadcast("watchdog", {"holding": True})
        elif not stale and self._watchdog_tripped:
            self._watchdog_tripped = False
            self.channel.broadcast("watchdog", {"holding": False})

    def _abort(self, fault: str, reason: str) -> None:
        """End the plan and the activity where they are: the command holds."""
        self._hold()
        if fault:
            self.fault, self.fault_reason = fault, reason
        log.warning("holding: %s", reason)
        self.channel.broadcast("abort", {"reason": reason, "fault": self.fault})

    def _hold(self) -> None:
        """End the plan and the activity; the DAQ keeps the last command written."""
        if self.plan is not None or self.runner.activity is not None:
            self.interruptions += 1
        self.plan, self.plan_name, self._pending, self.iteration = None, "", None, 0
        self._reading = None
        self._computing = None          # its thread ends on its own; the result is dropped
        try:
            self.runner.cancel()
        except Exception:  # noqa: BLE001 - e.g. no pose for the held strokes: the command still holds
            self.runner.activity = None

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
                self.plan, self.plan_name = None, ""
                return
            except _STEP_ERRORS as exc:
                self._abort("", str(exc))
                return
            kind = request[0]
            try:
                if kind == "record":
                    self._ended.append(request[1])      # journaled once this tick is published
                    sent = None
                    continue
                if kind == "iteration":
                    self.iteration, sent = request[1], None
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

    def _record(self, result) -> None:
        record = result.to_dict()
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

    def _publish(self, tick_s: float) -> None:
        """Every signal that changes per tick, staged in one numpy call, then published."""
        runner, t = self.runner, self.timing
        strokes, forces, pose, loads = runner.measured
        self.shm.stage(self._tick_index, [
            tick_s, time.time(), runner.step_count, runner.substep, self.iteration,
            PHASE_CODES[self.phase], *runner.command, *strokes, *forces, *runner.servo_error,
            *runner.target_pose.tolist(), *runner.cartesian_command, *pose, *loads,
            PRESSURE_CODES[self.daq.pressure], runner.limit_bits, t.period_s, t.compute_s,
            t.lateness_s, t.overruns, t.late_ticks, t.max_lateness_s, self.interruptions])
        if self.mixed is not None:
            self.shm.values["stiffness"][0] = self.mixed.stiffness
        self.shm.publish()
        self.shm.append_sample()

    @property
    def phase(self) -> str:
        if self.fault:
            return self.fault
        if self._watchdog_tripped:
            return "watchdog-hold"
        if self.plan_name == "mixed" and self.runner.activity is not None:
            return "mixed-iteration"
        if self._reading is not None or self._computing is not None:
            return "hold"
        return self.runner.phase

    # ---- commands (loop thread) ----------------------------------------------------------
    def _handle(self, request: Request) -> None:
        handler = self._handlers.get(request.method)
        try:
            if handler is None:
                raise CommandError("unknown-method", f"unknown method {request.method!r}; "
                                   f"known: {', '.join(sorted(self._handlers))}, estop, heartbeat, ping")
            if request.method in _NO_PARAMS and request.params:
                raise CommandError("invalid-params", f"{request.method} takes no parameters, got "
                                   f"{', '.join(sorted(request.params))}")
            result = handler(request.params, request) if request.method == "ack" else handler(request.params)
        except ValidationError as exc:
            self.channel.reply(request, error=CommandError("invalid-params", _short(exc)))
        except CommandError as exc:
            self.channel.reply(request, error=exc)
        except (ValueError, RuntimeError) as exc:
            self.channel.reply(request, error=CommandError(_error_code(exc), str(exc)))
        except Exception as exc:  # noqa: BLE001 - a handler's bug: a fault, not the end of the loop
            self.channel.reply(request, error=CommandError("internal", f"{request.method} failed: {exc!r}"))
            self._fault(f"command {request.method} failed: {exc!r}", exc)
        else:
            if result is not _DEFERRED:
                self.channel.reply(request, result=result)

    def _require_motion_allowed(self) -> None:
        if self.fault:
            raise CommandError("fault", f"{self.fault}: reset the fault first")
        if self._watchdog_tripped or (self.config.heartbeat_timeout_s > 0 and not self._heartbeat_seen):
            raise CommandError("watchdog", "no backend heartbeat: nothing new starts")
        if self.plan is not None or self.runner.activity is not None:
            raise CommandError("busy", f"busy ({self.phase}); cancel first")

    def _start_plan(self, name: str, plan) -> dict:
        self.plan, self.plan_name, self._pending = plan, name, None
        self._record_wall_from = time.monotonic()
        self._advance_plan(starting=True)
        # "time" is this tick's: a snapshot published at or after it shows the plan running
        # (or already ended); "interruptions" changes if the plan is ended early.
        return {"started": name, "phase": self.phase, "time": self.runner.time_s,
                "interruptions": self.interruptions}

    def _status(self, params: dict) -> dict:
        runner = self.runner
        return {"pid": os.getpid(), "phase": self.phase, "pressure": self.daq.pressure.value,
                "balanced": runner.balanced,
                "fault": self.fault, "fault_reason": self.fault_reason,
                "steps": runner.step_count, "time": runner.time_s, "interruptions": self.interruptions,
                "target_pose": runner.target_pose.tolist(), "command": list(runner.command),
                "journal": {"last_seq": self.journal.last_seq, "acked_seq": self.journal.acked_seq,
                            "unwritten": self._journaler.unwritten, "failure": self._journaler.failure},
                "timing": self._timing_summary(),
                "watchdog_holding": self._watchdog_tripped, "clients": self.channel.clients,
                "calibration": self._calibration_status({})["state"],
                "initial_stiffness": self._stiffness_status({})["source"]}

    def _timing_summary(self) -> dict:
        t = self.timing
        return {"ticks": t.ticks, "late_ticks": t.late_ticks, "overruns": t.overruns,
                "max_lateness_s": t.max_lateness_s, "last_compute_s": t.compute_s,
                "p50_period_error_s": t.percentile(50, "period"),
                "p99_period_error_s": t.percentile(99, "period"),
                "p99_lateness_s": t.percentile(99)}

    def _attach_specimen(self, params: dict) -> dict:
        """Bolt the simulated specimen on where the platform is now: its zero is this
        pose (issue 10 item 1). Pressure off and idle only (the plant confirms within
        a few ms, on this thread); a real specimen is bolted on by hand."""
        attach = getattr(self.daq, "attach_specimen", None)
        if attach is None:
            raise CommandError("not-supported", "this DAQ has no simulated specimen to attach")
        if self.daq.pressure is not Pressure.OFF:
            raise CommandError("unsafe", "attach the specimen with hydraulic pressure off")
        if self.plan is not None or self.runner.activity is not None:
            raise CommandError("busy", f"busy ({self.phase}); cancel first")
        time_s = attach()
        self.measured_stiffness, self.mixed = None, None     # measured before this specimen was on
        strokes, _forces, pose, _loads = self.runner.measured
        event = {"time_s": time_s, "strokes": list(map(float, strokes)), "pose": list(map(float, pose))}
        self.channel.broadcast("specimen-attached", event)
        return {"attached": True, **event}

    def _calibrate(self, params: dict) -> dict:
        """Start a calibration (issue 10 item 4) through the step machinery.

        ``method`` "lengths": the report's six-length method; "full": the full
        kinematic calibration (pins, lengths, LVDT gains, instrument frame).
        Both verify before and after (``verification``; null: not at all).
        Refused before any motion when the box has no external instrument (with
        ``instrument: "simulated"``), the paths are not identifiable or the
        paths or verification poses are beyond the limits. With ``instrument:
        "import"`` only the stops' strokes are kept, for
        :meth:`_calibration_import` (no verification: it needs the instrument live). A previous result not yet accepted is
        discarded once the new one has started.
        """
        request = _Calibrate.model_validate(params)
        if request.instrument == "simulated" and self._external_instrument() is None:
            raise CommandError("not-supported", "this DAQ has no simulated external instrument: "
                               "use instrument 'import' and calibration_import")
        self._require_motion_allowed()
        in_use = None if self.config.calibration is None else self.config.calibration.model_dump(mode="json")
        if request.method == "full":
            defaults = FullCalibrationSettings()
            settings = FullCalibrationSettings(poses=request.poses, seed=request.seed, samples=request.samples,
                                               step=request.step or defaults.step,
                                               max_condition=request.max_condition)
            truth = simulated_parameters(self.daq, self.runner.kinematics.geometry, gains_in_use(self.runner))
            plan = (full_calibration(self.runner, settings, request.verification, in_use, truth)
                    if request.instrument == "simulated" else full_stroke_stops(self.runner, settings, in_use))
        else:
            settings = CalibrationSettings(paths_m=request.paths_m, samples=request.samples,
                                           max_iterations=request.max_iterations,
                                           step=request.step or CalibrationSettings().step)
            plan = (lengths_calibration(self.runner, settings, request.verification, in_use)
                    if request.instrument == "simulated" else stroke_stops(self.runner, settings, in_use))
        result = self._start_plan("calibrate", plan)
        self.calibration = None
        return result

    def _controller_daq(self, config: WorkerConfig):
        """The DAQ the controller reads and commands: ``self.daq`` with the accepted
        LVDT gains divided out (:class:`GainCorrectedDaq`), or as it is."""
        gains = config.lvdt_gains()
        return self.daq if gains is None else GainCorrectedDaq(self.daq, gains)

    def _external_instrument(self):
        """The simulated box's external pose measurement (m, rad), or None on other DAQs."""
        return getattr(getattr(self.daq, "box", None), "measure_pose_externally", None)

    def _calibration_import(self, params: dict) -> dict:
        """Complete an ``awaiting-import`` calibration with the instrument's CSV
        (:mod:`control_worker.calibration.csv_import`); a bad CSV changes nothing.
        The full method identifies as a plan of its own (``calibration_status``
        "running", then "pending"; an identification that fails its checks ends it
        with the stops still awaiting their readings)."""
        text = _Import.model_validate(params).csv
        if self.calibration is None or self.calibration["state"] != "awaiting-import":
            raise CommandError("no-calibration", "no calibration is waiting for imported readings")
        kinematics = self.runner.kinematics
        if kinematics.geometry.initial_lengths_m.tolist() != self.calibration["initial_lengths_before_m"]:
            raise CommandError("unsafe", "the geometry changed since the strokes were taken: calibrate again")
        if self.calibration["method"] == "full":
            if gains_in_use(self.runner).tolist() != self.calibration["gains_before"]:
                raise CommandError("unsafe", "the LVDT gains changed since the strokes were taken: calibrate again")
            if self.plan is not None:
                raise CommandError("busy", f"busy ({self.phase}); cancel first")
            truth = simulated_parameters(self.daq, kinematics.geometry, gains_in_use(self.runner))
            identified = full_import(self.calibration, text, kinematics.geometry, kinematics.control_point_m, truth)
            return self._start_plan("calibrate", computation(identified))   # identified off the loop
        self.calibration = apply_import(self.calibration, text, kinematics.geometry, kinematics.control_point_m)
        return {"state": "pending", "error_norm_before": self.calibration["error_norm_before"],
                "error_norm_after": self.calibration["error_norm_after"]}

    def _calibration_status(self, params: dict) -> dict:
        """The calibration awaiting acceptance (``state`` "pending"), running, or none."""
        if self.plan_name == "calibrate":
            return {"state": "running", "phase": self.phase}
        return self.calibration or {"state": "none"}

    def _calibration_reject(self, params: dict) -> dict:
        """Discard the pending calibration; the geometry in use stays."""
        if self.calibration is None:
            raise CommandError("no-calibration", "no calibration is pending")
        self.calibration = None
        return {"state": "none"}

    def _reset_timing(self, params: dict) -> dict:
        """Start the timing statistics afresh (e.g. after start-up)."""
        self.timing = TimingStats()
        return {"reset": True}

    def _load_config(self, params: dict) -> dict:
        """Adopt a new configuration, idle only; every check comes before any change."""
        new = WorkerConfig.model_validate(params.get("config", {}))
        kinematics = None
        if new.hardware != self.config.hardware or new.control_point_m != self.config.control_point_m:
            if self.daq.pressure is not Pressure.OFF or self.runner.activity is not None:
                raise CommandError("unsafe", "the box or control point changes only with pressure off and idle")
            if new.hardware != self.config.hardware:
                raise CommandError("restart-required", "different hardware needs a worker restart")
            kinematics = Kinematics(new.geometry(), new.control_point_m)
        if self.runner.activity is not None:
            raise CommandError("busy", "configuration changes wait until the box is idle")
        if kinematics is None and new.calibration != self.config.calibration:
            if self.plan is not None:
                raise CommandError("busy", f"a calibration change waits until the box is idle ({self.phase})")
            kinematics = Kinematics(new.geometry(), new.control_point_m)
        gains_change = new.lvdt_gains() != self.config.lvdt_gains()
        if gains_change and (self.fault or self.runner.stopped or self.runner.limits.latched):
            raise CommandError("fault", "LVDT gains change only with no fault or trip latched: reset first")
        accepted = (self.calibration is not None and new.calibration is not None
                    and self.calibration.get("calibration_after") is not None
                    and new.calibration == CalibratedGeometry.model_validate(self.calibration["calibration_after"]))
        limits = new.limit_settings().build(preset(new.hardware.preset))
        strokes, forces, pose, loads = self.runner.measured
        if kinematics is not None:              # the pose and loads at the new control point
            pose = kinematics.forward(strokes, guess=pose)
            loads = kinematics.loads_to_cartesian(forces, pose)
        if violated := describe_violations(limits, strokes, forces, pose, loads):
            raise CommandError("limits-violated", "the present state is already outside the new limits: "
                               f"{'; '.join(violated)}; move inside them first or widen them")
        if gains_change:                # a new controller in the new units, holding the same raw command
            self._take_over_in_new_units(self._controller_daq(new), kinematics or self.runner.kinematics, limits,
                                         new.ramp_hold)
        elif kinematics is not None:
            self.runner.set_kinematics(kinematics)
        if new.control_point_m != self.config.control_point_m:
            self.measured_stiffness = None      # measured about the old control point
        self.config = new
        self.runner.limits = limits
        self.runner.settings = new.ramp_hold
        self.mixed = None
        if accepted:
            self.calibration = None             # the pending calibration, accepted
        return {"loaded": True}

    def _take_over_in_new_units(self, daq, kinematics: Kinematics, limits, settings: RampHoldSettings) -> None:
        """A new controller on ``daq`` (other LVDT gains): the command written so far,
        and the balanced servo offset, converted into its units, so the DAQ outputs
        the same command and nothing moves; the target is the strokes read now.
        Steps and time carry on."""
        old = self.runner
        ratio = _gain_scale(old.daq) / _gain_scale(daq)       # old units -> new units
        runner = StepRunner(daq, kinematics, limits, settings)
        runner.command = (np.array(old.command) * ratio).tolist()
        runner.integrator = np.array(runner.command) - runner.target_strokes
        runner.balance_offset = old.balance_offset * ratio
        runner.step_count, runner.time_s = old.step_count, old.time_s
        self.runner = runner

    def _auto_balance(self, params: dict) -> dict:
        if self.fault:
            raise CommandError("fault", f"{self.fault}: reset the fault first")
        self.runner.start_auto_balance(self.config.auto_balance)
        return {"phase": self.phase}

    def _pressure(self, params: dict) -> dict:
        state = _Pressure.model_validate(params).state
        if state is not Pressure.OFF and self.fault:
            raise CommandError("fault", f"{self.fault}: reset the fault first")
        self.runner.set_pressure(state)
        return {"pressure": self.daq.pressure.value}

    def _fault_reset(self, params: dict) -> dict:
        if self.fault == "e-stop" and self.daq.pressure is not Pressure.OFF:
            raise CommandError("unsafe", "e-stop: pressure must be off before the reset")
        if getattr(self.daq, "lost", False):       # a plant link whose plant died (PlantDaq)
            self._reconnect_plant()
        if self._journaler.failure:
            self._journaler.retry()         # a failure that persists faults again, with its reason
        self.fault, self.fault_reason, self.estop = "", "", False
        self.runner.reset()
        return {"phase": self.phase}

    def _reconnect_plant(self) -> None:
        """Attach to the plant restarted behind the link and take the box as it
        is now: the command it outputs is adopted, nothing is written, and with
        its pressure off a new safe start (auto-balance) is needed."""
        try:
            self.daq.reconnect()
        except RuntimeError as exc:
            raise CommandError("plant", f"{exc}; start the plant again before the reset") from None
        old = self.runner
        geometry = preset(self.config.hardware.preset)
        try:
            runner = StepRunner(self._controller_daq(self.config), old.kinematics,
                                self.config.limit_settings().build(geometry),
                                self.config.ramp_hold)
        except (ValueError, RuntimeError) as exc:
            self.daq.lost = True            # the old controller never commands the new plant
            raise CommandError("plant", f"cannot take over the restarted plant: {exc}") from None
        runner.step_count, runner.time_s = old.step_count, old.time_s
        self.runner = runner
        self.mixed = None
        log.warning("plant link %s: attached to the restarted plant", self.daq.name)

    def _jog(self, params: dict) -> dict:
        jog = _Jog.model_validate(params)
        self._require_motion_allowed()
        strokes = self.runner.target_strokes.copy()
        strokes[ACTUATOR_NAMES.index(jog.actuator)] += jog.delta_m
        return self._start_plan("jog", plans.stroke_step(strokes, jog.settings))

    def _move(self, params: dict) -> dict:
        move = _Move.model_validate(params)
        self._require_motion_allowed()
        return self._start_plan("move", plans.ramp_step(as_pose(move.pose, "pose"), move.settings))

    def _step(self, params: dict) -> dict:
        step = _Step.model_validate(params)
        target = as_pose(step.target, "target")
        self._require_motion_allowed()
        if not step.load_axes:
            return self._start_plan("step", plans.ramp_step(target, step.settings))
        return self._start_plan("mixed", plans.mixed_step(self._mixed(), target, step.load_axes))

    def _function(self, params: dict) -> dict:
        settings = FunctionSettings.model_validate(params)
        self._require_motion_allowed()
        centre = None
        if any(settings.offset):
            base = self.runner.target_pose if settings.space == "cartesian" else self.runner.target_strokes
            centre = np.asarray(base) + np.array(settings.offset)
        return self._start_plan("function", plans.function(settings, centre))

    def _playlist(self, params: dict) -> dict:
        playlist = _Playlist.model_validate(params)
        items = playlist.items(self.playlist_dir)
        self._require_motion_allowed()
        if any(load_axes for _target, load_axes in items):
            self._initial_stiffness()           # refused now, not at its first mixed target
        return self._start_plan("playlist", plans.playlist(items, self._mixed))

    def _cancel(self, params: dict) -> dict:
        self._abort("", "cancelled by the operator")
        return {"phase": self.phase}

    def _ack(self, params: dict, request: Request) -> object:
        """Handed to the journal thread (fsyncs, a rename): it replies."""
        self._journaler.acknowledge(request, _Ack.model_validate(params).up_to)
        return _DEFERRED

    def _shutdown(self, params: dict) -> dict:
        self.running = False
        return {"stopping": True}

    def _mixed(self) -> MixedModeController:
        if self.mixed is None:
            self.mixed = MixedModeController(self.runner, self._initial_stiffness(), self.config.mixed_mode)
        return self.mixed

    def _initial_stiffness(self) -> np.ndarray:
        """The K mixed mode starts from: the last measured in this session, else the
        configuration's ``mixed_mode.initial_stiffness``; never the plant's model."""
        if self.measured_stiffness is not None:
            return self.measured_stiffness
        configured = self.config.starting_stiffness()
        if configured is None:
            raise CommandError("no-stiffness", "mixed mode needs an initial stiffness: measure one "
                               "(measure_stiffness) or enter mixed_mode.initial_stiffness in the configuration")
        return configured

    def _measure_stiffness(self, params: dict) -> dict:
        """Start the stiffness probe (:mod:`control_worker.control.stiffness_probe`)
        around the present target pose; probes beyond the limits are refused here,
        before anything moves. The result is journaled as a ``stiffness-probe``
        record and, when usable, is the K the next mixed step starts from."""
        settings = StiffnessProbeSettings.model_validate(params)
        self._require_motion_allowed()
        probe = StiffnessProbe(self.runner.kinematics, self.runner.limits, settings)
        start, loads = self.runner.target_pose, self.runner.measured[3]
        probe.check(start, loads)
        return self._start_plan("measure_stiffness", plans.measure_stiffness(probe, start, loads))

    def _adopt_stiffness(self, measurement: StiffnessMeasurement) -> None:
        self.stiffness_measurement = measurement.to_dict()
        if not measurement.usable:
            log.warning("stiffness probe: not kept (%s)", "; ".join(measurement.warnings))
            return
        self.measured_stiffness, self.mixed = measurement.stiffness, None
        self.shm.values["stiffness"][0] = measurement.stiffness     # what a remote coordinator is given

    def _stiffness_status(self, params: dict) -> dict:
        """Where mixed mode's first K comes from ("measured", "configured" or
        "none"), that K, and the last measurement's record (or None)."""
        configured = self.config.starting_stiffness()
        source, k = (("measured", self.measured_stiffness) if self.measured_stiffness is not None
                     else ("configured", configured) if configured is not None else ("none", None))
        return {"source": source, "stiffness": None if k is None else k.tolist(),
                "measurement": self.stiffness_measurement}

    def close(self) -> None:
        """Stop the journal writer, close the channel, unlink shared memory."""
        self._journaler.stop()
        self._journaler.join(timeout=5)
        self.channel.close()
        self.journal.close()
        self.shm.close()

    @property
    def journal(self) -> StepJournal:
        """The step journal (the journal thread's: it may reopen it after a failure)."""
        return self._journaler.journal


# ---- command parameters -------------------------------------------------------------------
class _Params(BaseModel):
    model_config = {"extra": "forbid", "allow_inf_nan": False}


class _Pressure(_Params):
    state: Pressure


class _Jog(_Params):
    actuator: str
    delta_m: float
    settings: RampHoldSettings | None = None

    def model_post_init(self, _) -> None:
        if self.actuator not in ACTUATOR_NAMES:
            raise ValueError(f"unknown actuator {self.actuator!r}; use {', '.join(ACTUATOR_NAMES)}")


class _Move(_Params):
    pose: list[float]
    settings: RampHoldSettings | None = None


class _Step(_Params):
    target: list[float]
    load_axes: frozenset[str] = frozenset()
    settings: RampHoldSettings | None = None

    def model_post_init(self, _) -> None:
        parse_modes(set(self.load_axes))


class _PlaylistItem(_Params):
    target: list[float]
    load_axes: frozenset[str] = frozenset()


MAX_PLAYLIST_BYTES = 1 << 20
MAX_PLAYLIST_ITEMS = 10_000
_PLAYLIST_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}")


class _Playlist(_Params):
    targets: list[_PlaylistItem] | None = Field(None, max_length=MAX_PLAYLIST_ITEMS)
    file: str | None = Field(None, max_length=200)

    def items(self, playlist_dir: Path) -> list[tuple[np.ndarray, frozenset[str]]]:
        """The targets, given inline or read from ``file``: a plain name of a JSON
        list in ``playlist_dir`` (no other path: a command must not make the
        worker read whatever file it names), at most ``MAX_PLAYLIST_BYTES``."""
        if (self.targets is None) == (self.file is None):
            raise ValueError("give either 'targets' or 'file'")
        entries = self.targets
        if self.file is not None:
            if not _PLAYLIST_NAME.fullmatch(self.file):
                raise ValueError(f"a playlist file is a plain name (letters, digits, '.', '_', '-') "
                                 f"of a file in {playlist_dir}, not {self.file[:100]!r}")
            path = playlist_dir / self.file
            try:
                if path.stat().st_size > MAX_PLAYLIST_BYTES:
                    raise ValueError(f"playlist {self.file} is larger than {MAX_PLAYLIST_BYTES} bytes")
                raw = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"cannot read playlist {self.file}: {exc}") from None
            if not isinstance(raw, list) or len(raw) > MAX_PLAYLIST_ITEMS:
                raise ValueError(f"playlist {self.file} must be a JSON list of at most "
                                 f"{MAX_PLAYLIST_ITEMS} targets")
            entries = [_PlaylistItem.model_validate(e if isinstance(e, dict) else {"target": e})
                       for e in raw]
        if not entries:
            raise ValueError("the playlist is empty")
        out = []
        for k, entry in enumerate(entries):
            parse_modes(set(entry.load_axes))
            out.append((as_pose(entry.target, f"playlist item {k}"), entry.load_axes))
        return out


class _Calibrate(_Params):
    method: Literal["lengths", "full"] = "lengths"
    instrument: Literal["simulated", "import"] = "simulated"
    paths_m: list[tuple[float, float, float, float, float, float]] | None = Field(
        None, max_length=24, description="lengths: stroke paths; None: Table 4.1")
    samples: int = Field(200, ge=2, le=10_000, description="external readings averaged per stop")
    max_iterations: int = Field(3, ge=1, le=10, description="lengths: iterations of Eqs. 4.25-4.28")
    poses: int = Field(FullCalibrationSettings().poses, ge=9, le=200, description="full: identification poses")
    seed: int = Field(0, ge=0, description="full: seed of the candidate poses")
    # Within the presets' tight bands (±25.4 mm, ±5° on the 1/5th box) the actuators swing
    # less than on the CLI's free box: each initial length and its base pin's coordinate
    # along the actuator are told apart less well, and the scaled Jacobian's condition
    # number is 7-10·10³ whatever the number of poses (24-48), with the held-out errors
    # still ~0.01 % of full stroke. The worker's default allows that, not more.
    max_condition: float = Field(3e4, gt=1, le=1e6, description="full: of the gauge-fixed scaled Jacobian")
    step: RampHoldSettings | None = None
    verification: VerificationSettings | None = VerificationSettings()


class _Import(_Params):
    csv: str = Field(max_length=60_000, description="stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad rows")


class _Ack(_Params):
    up_to: int


def _gain_scale(daq) -> np.ndarray:
    """1 + g_j of a :class:`GainCorrectedDaq`, ones for any other DAQ."""
    return 1.0 + daq.gains if isinstance(daq, GainCorrectedDaq) else np.ones(6)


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


def _error_code(exc: Exception) -> str:
    """A stable code for a refusal (the message says the rest)."""
    for kind, code in ((LimitViolation, "limit"), (PressureInterlock, "interlock"),
                       (ControllerBusy, "busy"), (ControllerStopped, "stopped"),
                       (KinematicsError, "kinematics"), (ValueError, "invalid-params")):
        if isinstance(exc, kind):
            return code
    return "refused"


def _short(exc: ValidationError) -> str:
    return "; ".join(f"{'.'.join(map(str, e['loc'])) or 'params'}: {e['msg']}" for e in exc.errors())


__all__ = ["Worker", "WorkerConfig", "CommandError", "PHASES", "DOF_NAMES"]
