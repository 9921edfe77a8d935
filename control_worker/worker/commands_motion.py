"""The worker's commands that move the box or change its pressure (loop thread).

Each asks the safety authority (:mod:`control_worker.worker.safety`) first, and
holds at the measured strokes where it stops anything.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np

from control_worker.control.continuous import ContinuousTest
from control_worker.control.function_generator import FunctionSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import FUNCTION_SPEED_MARGIN, PressureInterlock, StepRunner
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, preset
from control_worker.hardware.daq import Pressure
from control_worker.kinematics import as_pose
from control_worker.worker import plans
from control_worker.worker.errors import CommandError
from control_worker.worker.params import (Cancel, ContinuousSamples, ContinuousStart, ContinuousTarget, Jog, Move,
                                          Playlist, PressureRequest, Step)

log = logging.getLogger(__name__)


class MotionCommands:
    """Pressure, safe start, fault reset, and every command that starts a motion."""

    def _auto_balance(self, params: dict) -> dict:
        self.safety.check_pressure(Pressure.LOW)        # nothing latched (it prepares a pressure rise)
        self.runner.start_auto_balance(self.config.auto_balance)
        return {"phase": self.phase}

    def _pressure(self, params: dict) -> dict:
        """Switch pressure. A rise (off → low, low → high) is the authority's to allow; the
        command is first set to the measured strokes (nothing wound up is pressurised)
        and the servo error then left is checked against the following-error bound."""
        state = PressureRequest.model_validate(params).state
        runner, safety = self.runner, self.safety
        # After an e-stop the pressure is off whatever a stale reading of the DAQ still says.
        present = Pressure.OFF if safety.estop else self.daq.pressure
        rising = PRESSURE_ORDER[state] > PRESSURE_ORDER[present]
        estops = safety.check_pressure(state, runner) if rising else safety.estops
        if PRESSURE_ORDER[state] - PRESSURE_ORDER[present] > 1:
            if not runner.balanced:
                raise PressureInterlock("actuators are not auto-balanced; run auto-balance first")
            raise CommandError("sequence", f"pressure rises one step at a time (off → low → high): it is "
                               f"{present.value}; ask for low first")
        if rising:
            if runner.activity is not None and runner.phase == "balancing":
                raise CommandError("busy", "auto-balance is running; pressure waits for it")
            if runner.balanced or self.daq.pressure is not Pressure.OFF:
                if self.plan is not None or runner.activity is not None:
                    self._abort("", f"pressure {state.value} asked: the motion ends, holding at the "
                                "measured strokes")
                runner.hold_measured()
                self._check_servo_error_before_rise(state)
        try:
            runner.set_pressure(state)
        except RuntimeError:
            safety.confirm_pressure(state, estops)      # an e-stop meanwhile is the answer
            raise
        safety.confirm_pressure(state, estops)
        return {"pressure": self.daq.pressure.value}

    def _check_servo_error_before_rise(self, state: Pressure) -> None:
        """The command the rise would pressurise must be one the pistons follow, read
        from sensors that are alive (a frozen LVDT hides where its piston is)."""
        silent = self.runner.limits.unchanged_channels(self.runner.time_s, SENSOR_ALIVE_S)
        if silent:
            raise CommandError("unsafe", f"pressure {state.value} refused: {', '.join(silent)} reading has not "
                               f"changed for {SENSOR_ALIVE_S * 1e3:.0f} ms (a dead sensor?)")
        bounds = self.runner.limits.following_error_m
        errors = [c - s for c, s in zip(self.runner.command, self.runner.measured[0])]
        worst = max(range(6), key=lambda j: abs(errors[j]) / bounds[j])
        if not abs(errors[worst]) <= bounds[worst]:
            raise CommandError("unsafe", f"pressure {state.value} refused: {ACTUATOR_NAMES[worst]} command is "
                               f"{errors[worst] * 1e3:+.3f} mm from its stroke (bound "
                               f"{bounds[worst] * 1e3:.3f} mm); auto-balance with pressure off first")

    def _fault_reset(self, params: dict) -> dict:
        """Clear the e-stop, a fault, the latched trips and a restart hold. After an e-stop
        pressure must be off first, the command is set to where the pistons are, and
        pressure rises again only by a new request (through the safe start)."""
        after_estop = self.safety.estop
        self.safety.reset(self.runner, self.daq.pressure)
        if getattr(self.daq, "lost", False):       # a plant link whose plant died (PlantDaq)
            self._reconnect_plant()
        if self._journaler.failure:
            self._journaler.retry()         # a failure that persists faults again, with its reason
        self.runner.reset()
        if after_estop and self.plan is None and self.runner.activity is None:
            self.runner.hold_measured()         # where the pistons crept to with pressure off
        self.safety.save(self.runner, force=True)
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

    def _require_motion_allowed(self) -> None:
        """The authority's answer, then: one motion at a time."""
        self.safety.check_motion(self.runner, heartbeat_required=self.config.heartbeat_timeout_s > 0)
        if self.plan is not None or self.runner.activity is not None:
            raise CommandError("busy", f"busy ({self.phase}); cancel first")

    def _step_settings(self, settings: RampHoldSettings | None) -> RampHoldSettings | None:
        """A step's own settings, refused where looser than the configuration's."""
        if settings is not None:
            settings.check_within(self.config.ramp_hold)
        return settings

    def _jog(self, params: dict) -> dict:
        jog = Jog.model_validate(params)
        self._require_motion_allowed()
        strokes = self.runner.target_strokes.copy()
        strokes[ACTUATOR_NAMES.index(jog.actuator)] += jog.delta_m
        return self._start_plan("jog", plans.stroke_step(strokes, self._step_settings(jog.settings)))

    def _move(self, params: dict) -> dict:
        move = Move.model_validate(params)
        self._require_motion_allowed()
        self._check_start_tick(move.start_tick)
        return self._start_plan("move", plans.ramp_step(as_pose(move.pose, "pose"),
                                                        self._step_settings(move.settings)), move.start_tick,
                                move.station_step)

    def _step(self, params: dict) -> dict:
        step = Step.model_validate(params)
        target = as_pose(step.target, "target")
        self._require_motion_allowed()
        self._check_start_tick(step.start_tick)
        settings = self._step_settings(step.settings)
        if not step.load_axes:
            return self._start_plan("step", plans.ramp_step(target, settings), step.start_tick, step.station_step)
        return self._start_plan("mixed", plans.mixed_step(self._mixed(), target, step.load_axes), step.start_tick,
                                step.station_step)

    def _check_start_tick(self, start_tick: int | None) -> None:
        """A motion to start on station tick ``start_tick`` (None: now): refused outside a
        station, on the virtual clock (its ticks are not the station's), for a tick already
        past or more than ``START_TICK_AHEAD_S`` ahead, and with pressure off. The motion's
        own checks (limits, increments, speed) follow, all before anything waits."""
        if start_tick is None:
            return
        link = self.station_link
        if link is None:
            raise CommandError("not-in-station", "start_tick is a station tick: this worker is not in a station")
        if not self.realtime:
            raise CommandError("virtual-clock", "start_tick: this worker runs on the virtual clock, whose "
                               "ticks are not the station's")
        now, most = self.station_tick, int(START_TICK_AHEAD_S * link.rate_hz)
        if start_tick < now:
            raise CommandError("late", f"start_tick {start_tick} is past: the station is at tick {now}")
        if start_tick - now > most:
            raise CommandError("too-far-ahead", f"start_tick {start_tick} is {start_tick - now} ticks ahead of "
                               f"the station's tick {now}; at most {most} ({START_TICK_AHEAD_S:g} s)")
        if self.daq.pressure is Pressure.OFF:
            raise CommandError("refused", "hydraulic pressure is off; no motion is possible")

    def _function(self, params: dict) -> dict:
        settings = FunctionSettings.model_validate(params)
        self._require_motion_allowed()
        centre = None
        if any(settings.offset):
            base = self.runner.target_pose if settings.space == "cartesian" else self.runner.target_strokes
            centre = np.asarray(base) + np.array(settings.offset)
        return self._start_plan("function", plans.function(settings, centre))

    def _playlist(self, params: dict) -> dict:
        playlist = Playlist.model_validate(params)
        items = playlist.items(self.playlist_dir)
        self._require_motion_allowed()
        if playlist.continuous is not None:
            return self._continuous_playlist(items, playlist.continuous)
        # The displacement targets up to the first mixed one, where the box will be is known:
        # each is checked (bands, increments, rated speed) before anything moves.
        ahead = [target for target, _ in itertools.takewhile(lambda item: not item[1], items)]
        self.runner.check_steps(ahead)
        if any(load_axes for _target, load_axes in items):
            self._initial_stiffness()           # refused now, not at its first mixed target
        return self._start_plan("playlist", plans.playlist(items, self._mixed))

    def _continuous_playlist(self, items, continuous) -> dict:
        """The rows as one continuous path, a row every ``interval_s``: every row checked (limits,
        increments, speed) before anything moves; the rows must hold the same DOFs in load."""
        load_axes = {axes for _target, axes in items}
        if len(load_axes) > 1:
            raise ValueError("a continuous playlist holds the same DOFs in load control on every row")
        axes = next(iter(load_axes))
        modes = ["load" if name in axes else "displacement" for name in DOF_NAMES]
        stiffness = self._initial_stiffness() if axes else None
        test = ContinuousTest(self.runner, stiffness, modes, continuous.interval_s / self.runner.daq.period_s,
                              continuous.settings(), self.config.mixed_mode)
        test.follow([target for target, _axes in items], continuous.interval_s, FUNCTION_SPEED_MARGIN)
        return self._start_plan("playlist", plans.continuous_path(test, self.runner, len(items)))

    def _continuous(self, params: dict) -> dict:
        """A continuous path fed one target at a time (``continuous_target``); its samples are
        read with ``continuous_samples``, it ends with ``continuous_end`` (holding at its last
        target) or with any fault. The first target must come within the path's ``max_wait_s``."""
        start = ContinuousStart.model_validate(params)
        self._require_motion_allowed()
        modes = ["load" if name in start.load_axes else "displacement" for name in DOF_NAMES]
        stiffness = self._initial_stiffness() if start.load_axes else None
        test = ContinuousTest(self.runner, stiffness, modes, start.interval_s / self.runner.daq.period_s,
                              start.settings(), self.config.mixed_mode)
        answer = self._start_plan("continuous", plans.continuous_path(test, self.runner))
        self.continuous_test = test
        return answer

    def _streaming(self) -> ContinuousTest:
        """The continuous path that runs now, else refused."""
        test = self.continuous_test
        if self.plan_name != "continuous" or test is None or test.done:
            raise CommandError("not-continuous", "no continuous path runs (start one with continuous)")
        return test

    def _continuous_target(self, params: dict) -> dict:
        """The path's next target (6: m, rad; N, N·m on its load axes), checked against the limits
        before the path heads for it; refused while the one before is not reached."""
        target = as_pose(ContinuousTarget.model_validate(params).target, "target")
        # Each target is a motion asked for: the authority answers it first, as it answers a
        # step (after an e-stop the refusal says so, not only that the path has ended).
        self.safety.check_motion(self.runner, heartbeat_required=self.config.heartbeat_timeout_s > 0)
        test = self._streaming()
        test.post_target(target)
        return {"posted": test.posted}

    def _continuous_samples(self, params: dict) -> dict:
        """The samples of the running (or last) continuous path after index ``after``."""
        after = ContinuousSamples.model_validate(params).after
        test = self.continuous_test
        if test is None:
            raise CommandError("not-continuous", "no continuous path has run")
        samples = [{"index": s.index, "time_s": s.time_s, "target": s.target.tolist(),
                    "measured": s.measured.tolist(), "loads": s.loads.tolist(), "late_ticks": s.late_ticks}
                   for s in test.samples[after:]]
        return {"samples": samples, "reached": test.reached, "posted": test.posted, "done": test.done,
                "running": self.plan_name == "continuous" and not test.done, "delay_s": test.delay_s,
                "compensated_delay_s": test.compensated_delay_s}

    def _continuous_end(self, params: dict) -> dict:
        """No more targets: the path ends once the posted one is reached, holding there."""
        test = self._streaming()
        test.finish()
        return {"posted": test.posted}

    def _cancel(self, params: dict) -> dict:
        """End the motion where it is (the box holds), saying who and why (:class:`Cancel`); a
        ramp-hold step it ends is journaled as ended early."""
        reason = Cancel.model_validate(params).describe()
        activity, plan, ticks = self.runner.activity, self.plan_name, dict(self._plan_ticks)
        self._abort("", reason)
        self._journal_ended_early(activity, plan, reason, ticks)
        return {"phase": self.phase}

    def _attach_specimen(self, params: dict) -> dict:
        """Bolt the simulated specimen on where the platform is now: its zero is this
        pose. Pressure off and idle only (the plant confirms within a few ms, on
        this thread); a real specimen is bolted on by hand."""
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


PRESSURE_ORDER = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}
#: Before a pressure rise every stroke and force reading must have changed within this
#: long, s. Live channels' noise (σ 1.5 µm and 2 N over ADC steps of 0.4 µm and 0.03 N)
#: repeats a reading a few percent of the time, so 50 identical readings in a row (at
#: 1 kHz) do not happen on a live channel; the frozen-channel trip waits longer (1 s).
SENSOR_ALIVE_S = 0.05
#: How far ahead a motion's start tick may be, s: a start the operator no longer expects is refused.
START_TICK_AHEAD_S = 10.0
