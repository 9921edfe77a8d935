"""The control worker: the fixed-rate loop that owns the box (DESIGN §2).

Every tick: wait for the clock → take queued commands → the safety authority's
e-stop, the station's hold word, watchdog and state file → a ramp parked for this
station tick starts → controller tick (DAQ read, kinematics,
limits, the activity's command, DAQ write) → advance the running plan → plant
(simulated box, virtual clock or in-process) → publish the state to shared
memory and append a sample → timing. E-stop and heartbeats arrive on the
channel's reading thread and act at once. Completed steps go to the durable
journal on a writer thread (an fsync can take tens of milliseconds: never
inside a tick) and are pushed to the backend as events; the same thread
records the backend's acknowledgements.

Whether the box may move and whether pressure may rise is decided in one place,
the safety authority (:mod:`control_worker.worker.safety`); its latches survive
a restart. The commands are grouped by concern in mixins: motion and pressure
(``commands_motion``), stiffness (``commands_stiffness``), calibration
(``commands_calibration``), configuration (``commands_config``); plans are
advanced by ``plan_driver``; the journal is reached through ``journal_link``.

Nothing that goes wrong inside a tick ends the process: a reading that is not
a number, a plant that died, a bug in a plan, a journal that cannot write —
each is a *fault*: the plan and the activity end where they are (the box holds
at its measured strokes), the phase is "fault", one ``abort`` event and one log
line say why, and nothing moves again until ``fault_reset``.

In a station (``station``: its block's name and this box's id) the real-time
loop ticks on the station's clock (its ``time`` is station time, its tick k the
station's tick k), the safety authority raises and reads the station's hold
word, and a step or move may wait for a station tick to start on.
"""

from __future__ import annotations

import concurrent.futures
import gc
import logging
import os
import time
from pathlib import Path

import numpy as np
from pydantic import ValidationError

from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.control.mixed_mode import MixedModeController
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import DOF_NAMES, preset
from control_worker.hardware.daq import Pressure
from control_worker.hardware.factory import build_daq
from control_worker.kinematics import Kinematics, KinematicsError
from control_worker.station.link import StationLink
from control_worker.worker.channel import CommandChannel, Request
from control_worker.worker.clock import RealtimeClock, TimingStats, VirtualClock
from control_worker.worker.commands_calibration import CalibrationCommands
from control_worker.worker.commands_config import ConfigCommands
from control_worker.worker.commands_motion import MotionCommands
from control_worker.worker.commands_stiffness import StiffnessCommands
from control_worker.worker.config import WorkerConfig
from control_worker.worker.errors import CommandError, error_code, short
from control_worker.worker.journal import StepJournal
from control_worker.worker.journal_link import Journaler
from control_worker.worker.params import Ack
from control_worker.worker.plan_driver import STEP_ERRORS, PlanDriver
from control_worker.worker.safety import SafetyAuthority
from control_worker.worker.shared_state import PHASE_CODES, PHASES, SharedStateWriter

log = logging.getLogger(__name__)

PRESSURE_CODES = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}
# The signals _publish stages each tick, in its order ("wall_time": a clock the
# backend shares, for telemetry latency).
_TICK_SIGNALS = ("time", "wall_time", "step", "substep", "iteration", "phase", "actuator_command",
                 "stroke", "force", "servo_error", "cartesian_target", "cartesian_command",
                 "measured_displacement", "measured_load", "pressure_state", "limit_state", "period_s",
                 "compute_s", "lateness_s", "overruns", "late_ticks", "max_lateness_s", "interruptions")
_NO_PARAMS = frozenset({"status", "auto_balance", "fault_reset", "shutdown", "reset_timing",
                        "attach_specimen", "calibration_status", "calibration_reject", "stiffness_status"})
_DEFERRED = object()        # a handler's result: the reply is sent later, by another thread

#: Longest an idle virtual-clock loop blocks at each tick for a command, s (see Worker.run):
#: one period of the default 1 kHz, so that idle virtual time runs at about real time.
IDLE_WAIT_S = 0.001


class Worker(MotionCommands, StiffnessCommands, CalibrationCommands, ConfigCommands, PlanDriver):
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
    station : (str, str), optional
        The station block's name and this box's id: the worker is that box of the
        station (its block must exist, of this rate, with this box).
    """

    def __init__(self, config: WorkerConfig, socket_path: str, shm_name: str, journal_dir: Path,
                 clock: str = "realtime", rate_hz: float = 1000.0, daq=None,
                 station: tuple[str, str] | None = None):
        self.config = config
        self.realtime = clock == "realtime"
        self.station_link = None if station is None else _station_link(station, rate_hz)
        self.clock = self._loop_clock(rate_hz)
        self._started_s = self.clock.now_s()        # where ``run(seconds)`` counts from
        self.station_tick = 0           # the station tick this tick is (in a station)
        self.daq = build_daq(config.hardware, rate_hz, clock=clock) if daq is None else daq
        self.runner = StepRunner(self._controller_daq(config), Kinematics(config.geometry(), config.control_point_m),
                                 config.limit_settings().build(preset(config.hardware.preset)), config.ramp_hold)
        self.timing = TimingStats()
        self.plan = None
        self.plan_name = ""
        self.continuous_test = None     # the last continuous path fed by continuous_target
        self._record_wall_from = time.monotonic()   # where the next record's wall_s starts
        self._ended: list = []          # results of steps ended in this tick, not yet journaled
        self._pending: str | None = None
        self._reading: tuple[list, list, int] | None = None     # a "read" request: poses, strokes, samples
        self._parked: tuple | None = None       # the first ramp of a plan waiting for its start tick
        self._start_at: int | None = None       # that start tick
        self._plan_ticks: dict = {}             # the plan's start_tick, ramp_started_tick (journaled)
        self._computing: concurrent.futures.Future | None = None   # a "compute" request, on its own thread
        self.calibration: dict | None = None     # the finished calibration awaiting an admin, or None
        self.iteration = 0              # iterative ramp of the running mixed-mode step (0: none)
        self.progress: dict | None = None   # the running plan's part: {"index", "count", "of"} (plans)
        self.mixed: MixedModeController | None = None
        # The last usable measure_stiffness result: the K mixed mode starts from (N/m, N·m/rad, ...)
        self.measured_stiffness: np.ndarray | None = None
        self.stiffness_measurement: dict | None = None      # the last measurement's record, usable or not
        self.interruptions = 0          # plans and steps ended before their end (abort, cancel, fault)
        self.running = True             # cleared by shutdown or a signal, also before run()
        self._last_heartbeat = time.monotonic()
        self._journaler = Journaler(StepJournal(Path(journal_dir)))
        # The one place that decides whether the box may move and pressure may rise;
        # it restores the previous worker's latches before anything can be commanded.
        self.safety = SafetyAuthority(Path(journal_dir), lambda: self.daq)
        self.safety.start(self.runner, Pressure(config.restart_pressure))
        if self.station_link is not None:
            # Joined after start(): a latch restored from the state file raised the hold word
            # when it latched, in the worker before this one.
            self.safety.station = self.station_link.member(station[1])
        if self.safety.restart.reason:
            self._hold_after_restart()
        self.playlist_dir = Path(journal_dir).parent / "playlists"     # beside the journal, in the data folder
        # The state segment before the socket: a client that reached the worker finds it.
        self.shm = SharedStateWriter.create(shm_name, boxes=1)
        self._tick_index = self.shm.staging_index(_TICK_SIGNALS)
        try:
            self.channel = CommandChannel(socket_path, {"estop": self._on_estop, "heartbeat": self._on_heartbeat,
                                                        "ping": lambda r: "pong"},
                                          on_connect=self._on_connect)
        except BaseException:
            self.shm.close()
            raise
        self._journaler.channel = self.channel
        self._journaler.start()
        self._handlers = {
            "status": self._status, "load_config": self._load_config, "auto_balance": self._auto_balance,
            "pressure": self._pressure, "fault_reset": self._fault_reset, "jog": self._jog,
            "move": self._move, "step": self._step, "function": self._function,
            "playlist": self._playlist, "cancel": self._cancel, "ack": self._ack,
            "continuous": self._continuous, "continuous_target": self._continuous_target,
            "continuous_samples": self._continuous_samples, "continuous_end": self._continuous_end,
            "shutdown": self._shutdown, "reset_timing": self._reset_timing,
            "attach_specimen": self._attach_specimen, "calibrate": self._calibrate,
            "calibration_status": self._calibration_status, "calibration_reject": self._calibration_reject,
            "calibration_import": self._calibration_import,
            "measure_stiffness": self._measure_stiffness, "stiffness_status": self._stiffness_status,
        }

    # ---- immediate (reading thread) ---------------------------------------------------
    def _on_estop(self, request: Request) -> dict:
        """Latched here, on the reading thread, before any later request is looked at."""
        self.safety.emergency_stop(self.runner)
        return {"estop": True}

    def _on_heartbeat(self, request: Request) -> dict:
        self._last_heartbeat = time.monotonic()
        self.safety.heartbeat_seen = True
        return {"time": self.runner.time_s}

    def _on_connect(self, client) -> None:
        """A new client: the unacknowledged steps, and why the worker holds after a restart."""
        self._journaler.redeliver(client)
        if self.safety.restart.reason:
            client.send({"event": "restarted", "data": self.safety.restart.to_dict()})

    def _hold_after_restart(self) -> None:
        """A restarted worker holds at the measured strokes when the command its DAQ still
        outputs is not one the pistons follow (a command wound up before the crash)."""
        runner = self.runner
        errors = np.abs(np.array(runner.command) - np.array(runner.measured[0]))
        if np.any(errors > np.array(runner.limits.following_error_m)):
            log.warning("restarted: the held command is %.3f mm from the strokes; holding at the strokes",
                        errors.max() * 1e3)
            runner.balance_offset = np.zeros(6)
            runner.hold_measured()

    def _loop_clock(self, rate_hz: float):
        """The loop's clock: virtual, real time, or real time on the station's ticks."""
        if not self.realtime:
            return VirtualClock(rate_hz)
        link = self.station_link
        return RealtimeClock(rate_hz) if link is None else RealtimeClock(rate_hz, origin_ns=link.epoch_ns)

    @property
    def fault(self) -> str:
        """The latched fault ("", "fault" or "e-stop"): the safety authority's."""
        return self.safety.fault

    @property
    def fault_reason(self) -> str:
        return self.safety.fault_reason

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
                if seconds is not None and tick_s - self._started_s >= seconds:
                    break
                if not self.realtime and self.plan is None and self.runner.activity is None:
                    # An idle virtual loop blocks at every tick until a command comes or
                    # IDLE_WAIT_S passed: the command and journal threads get the GIL at
                    # once (they waited the interpreter's switch interval behind a loop
                    # that never sleeps), and idle time runs at about real time instead of
                    # flat out (an idle worker with its simulated box takes ~14 % of a core,
                    # ~31 % at a fifth of a period, ~45 % flat out: test sessions run
                    # several). While something moves it runs flat out.
                    self.channel.wait_for_requests(IDLE_WAIT_S)
                if tick_s >= next_gc and compute_s < 0.3 * self.clock.period_s:
                    gc.collect(0)        # the young generation, in this tick's slack
                    next_gc = tick_s + 1.0
        finally:
            gc.enable()

    def _tick(self, tick_s: float) -> None:
        runner = self.runner
        runner.time_s = tick_s
        link = self.station_link
        if link is not None:
            self.station_tick = link.tick_of(tick_s) if self.realtime else link.tick_now()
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
                self._record(*self._ended.pop(0))
            except Exception as exc:  # noqa: BLE001
                self._fault(f"journaling a step failed: {exc!r}", exc)

    def _control(self, tick_s: float) -> None:
        """The tick's control work (after the commands): any exception is a fault."""
        runner, safety = self.runner, self.safety
        station_hold = safety.station_hold()            # another box's raise
        if station_hold:
            # Held first, then latched: the state file's write (it may wait behind an fsync)
            # never delays the hold's command.
            self._abort("fault", station_hold, raises=False)
        if safety.estop_to_act_on():
            self._abort("e-stop", "emergency stop")
        if safety.station is not None:
            safety.station.beat()
        if self._journaler.failure and not self.fault:
            self._fault(self._journaler.failure)
        if safety.write_failure and not self.fault:
            self._fault(safety.write_failure)
        self._watchdog()
        self._start_if_due()
        try:
            runner.tick()
        except STEP_ERRORS as exc:
            raised = safety.tripped(exc)            # a trip raises the hold word; its stop does not again
            self._abort("fault" if runner.stopped else "", str(exc), raises=not raised)
        safety.save(runner)                     # a trip latched or cleared this tick goes to disk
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
        self._hold(reason)
        if not self.safety.latch_fault("fault", reason, self.runner):
            return
        log.error("fault, holding: %s", reason, exc_info=exc)
        self.channel.broadcast("abort", {"reason": reason, "fault": self.fault})

    def _watchdog(self) -> None:
        timeout = self.config.heartbeat_timeout_s
        if timeout <= 0:
            return
        stale = time.monotonic() - self._last_heartbeat > timeout
        safety = self.safety
        if stale and not safety.watchdog_holding:
            safety.watchdog_holding = True
            if self.runner.activity is not None or self.plan is not None:
                self._abort("", "no backend heartbeat: holding at the measured strokes")
            self.channel.broadcast("watchdog", {"holding": True})
        elif not stale and safety.watchdog_holding:
            safety.watchdog_holding = False
            self.channel.broadcast("watchdog", {"holding": False})

    def _abort(self, fault: str, reason: str, raises: bool = True) -> None:
        """End the plan and the activity where they are: the box holds at its measured strokes.
        ``fault``: latched too (``raises``: a new fault raises the station's hold word)."""
        self._hold(reason)
        if fault:
            self.safety.latch_fault(fault, reason, self.runner, raises)
        log.warning("holding: %s", reason)
        self.channel.broadcast("abort", {"reason": reason, "fault": self.fault})

    def _hold(self, reason: str) -> None:
        """End the plan and the activity; the command is set to the measured strokes
        (plus the balanced servo offset), the integrator cleared to that offset. A ramp
        still waiting for its start tick is journaled as ended early for ``reason``."""
        if self.plan is not None or self.runner.activity is not None:
            self.interruptions += 1
        self._end_parked(reason)
        self.plan, self.plan_name, self._pending, self.iteration, self.progress = None, "", None, 0, None
        self._reading = None
        self._computing = None          # its thread ends on its own; the result is dropped
        try:
            self.runner.cancel()
        except Exception:  # noqa: BLE001 - e.g. no pose for the held strokes: the command still holds
            self.runner.activity = None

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
        if self.safety.watchdog_holding:
            return "watchdog-hold"
        if self.plan_name == "mixed" and self.runner.activity is not None:
            return "mixed-iteration"
        if self._reading is not None or self._computing is not None or self._parked is not None:
            return "hold"
        return self.runner.phase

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
            self.channel.reply(request, error=CommandError("invalid-params", short(exc)))
        except CommandError as exc:
            self.channel.reply(request, error=exc)
        except (ValueError, RuntimeError) as exc:
            self.channel.reply(request, error=CommandError(error_code(exc), str(exc)))
        except Exception as exc:  # noqa: BLE001 - a handler's bug: a fault, not the end of the loop
            self.channel.reply(request, error=CommandError("internal", f"{request.method} failed: {exc!r}"))
            self._fault(f"command {request.method} failed: {exc!r}", exc)
        else:
            if result is not _DEFERRED:
                self._answer(request, result)

    def _answer(self, request: Request, result: object) -> None:
        """Reply ``result``; one that cannot be sent as JSON (a handler's bug: a numpy value) is
        answered as an internal error and is a fault, never the end of the loop."""
        try:
            self.channel.reply(request, result=result)
        except (TypeError, ValueError) as exc:
            self.channel.reply(request, error=CommandError(
                "internal", f"{request.method}: its answer could not be sent: {exc!r}"))
            self._fault(f"command {request.method}: its answer could not be sent: {exc!r}", exc)

    def _status(self, params: dict) -> dict:
        runner = self.runner
        return {"pid": os.getpid(), "phase": self.phase, "pressure": self.daq.pressure.value,
                "balanced": runner.balanced,
                "fault": self.fault, "fault_reason": self.fault_reason,
                "steps": runner.step_count, "time": runner.time_s, "interruptions": self.interruptions,
                "target_pose": runner.target_pose.tolist(), "command": list(runner.command),
                "measured_pose": list(map(float, runner.measured[2])),
                "plan": self._plan_status(),
                "servo_tolerance_m": list(runner.settings.tolerance_m),
                "jacobian": self._jacobian_at_measured(),
                "journal": {"last_seq": self.journal.last_seq, "acked_seq": self.journal.acked_seq,
                            "unwritten": self._journaler.unwritten, "failure": self._journaler.failure},
                "timing": self._timing_summary(),
                "watchdog_holding": self.safety.watchdog_holding, "clients": self.channel.clients,
                "restarted": self.safety.restart.to_dict(),
                "calibration": self._calibration_status({})["state"],
                "initial_stiffness": self._stiffness_status({})["source"],
                "station": self._station_status()}

    def _station_status(self) -> dict | None:
        """The station this box is in: its block, this box, the tick, the policy and the hold word."""
        link, member = self.station_link, self.safety.station
        if link is None or member is None:
            return None
        return {"name": link.name, "box": member.box, "tick": self.station_tick, "hold_all": link.hold_all,
                "hold": link.hold().to_dict()}

    def _jacobian_at_measured(self) -> list | None:
        """J_k = ∂l/∂u at the measured pose (Eq. A.4): what a page turns a pose increment
        into stroke increments with, to compare them with ``servo_tolerance_m``."""
        try:
            return self.runner.kinematics.jacobian(self.runner.measured[2]).tolist()
        except (KinematicsError, ValueError, np.linalg.LinAlgError):
            return None

    def _timing_summary(self) -> dict:
        t = self.timing
        return {"ticks": t.ticks, "late_ticks": t.late_ticks, "overruns": t.overruns,
                "max_lateness_s": t.max_lateness_s, "last_compute_s": t.compute_s,
                "p50_period_error_s": t.percentile(50, "period"),
                "p99_period_error_s": t.percentile(99, "period"),
                "p99_lateness_s": t.percentile(99)}

    def _controller_daq(self, config: WorkerConfig):
        """The DAQ the controller reads and commands: ``self.daq`` with the accepted
        LVDT gains divided out (:class:`GainCorrectedDaq`), or as it is."""
        gains = config.lvdt_gains()
        return self.daq if gains is None else GainCorrectedDaq(self.daq, gains)

    def _ack(self, params: dict, request: Request) -> object:
        """Handed to the journal thread (fsyncs, a rename): it replies."""
        self._journaler.acknowledge(request, Ack.model_validate(params).up_to)
        return _DEFERRED

    def _shutdown(self, params: dict) -> dict:
        self.running = False
        return {"stopping": True}

    def close(self) -> None:
        """Stop the journal writer, close the channel, unlink shared memory, leave the
        station; the safety state is marked as left by a clean shutdown (its latches stay)."""
        self.safety.close(self.runner)
        self._journaler.stop()
        self._journaler.join(timeout=5)
        self.channel.close()
        self.journal.close()
        self.shm.close()
        if self.station_link is not None:     # after the channel: no e-stop raises on it any more
            self.safety.station.leave()
            self.safety.station = None
            self.station_link.close()

    @property
    def journal(self) -> StepJournal:
        """The step journal (the journal thread's: it may reopen it after a failure)."""
        return self._journaler.journal


def _station_link(station: tuple[str, str], rate_hz: float) -> StationLink:
    """The station block ``station[0]``, checked for this worker: box ``station[1]`` in it, its rate."""
    name, box = station
    link = StationLink.attach(name)
    if box not in link.box_ids:
        link.close()
        raise ValueError(f"box {box!r} is not in station {name!r} (boxes: {', '.join(link.box_ids)})")
    if link.rate_hz != rate_hz:
        rate = link.rate_hz
        link.close()
        raise ValueError(f"station {name!r} ticks at {rate:g} Hz, not {rate_hz:g} Hz: its boxes run at its rate")
    return link


__all__ = ["Worker", "WorkerConfig", "CommandError", "PHASES", "DOF_NAMES"]
