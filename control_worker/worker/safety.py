"""The one safety authority of a worker: may the box move, may pressure rise.

Every command handler and every tick asks it; nothing else decides. Its state
is the e-stop, the fault (and why), the watchdog's hold and the restart hold;
the latched limit trips are the controller's (:class:`~control_worker.limits.Limits`)
and are read through it, so one answer covers all of them.

An e-stop is latched on the thread that reads it (the command channel's reading
thread), before any later command is looked at: the flag is set, the DAQ's
e-stop is tripped and the state file written, in that order, with no lock that
a slower request could hold. A pressure rise is decided in two halves around
the DAQ request: refused if an e-stop or fault is latched, and after the request
is out, checked again: an e-stop that arrived in between trips the DAQ's e-stop
once more, after the request, so the plant (which applies an e-stop after any
pressure request of the same tick) ends with pressure off.

The latches survive a restart: the state is written atomically (a temporary file
renamed over the old one) at every change, with ``running`` true while a worker
owns it and false after a clean shutdown. A worker that starts on a state file
still marked running (the previous worker was killed or crashed), or that finds
latches in it, comes up holding: pressure at most what the configuration's
``restart_pressure`` allows, nothing moves until ``fault_reset``, and after an
e-stop pressure rises only through a new request.

In a station (``station``, a :class:`~control_worker.station.link.StationMember`)
the authority also raises the station's hold word, once per cause, on the
thread that latched: its own e-stop (on the reading thread, after the DAQ's
e-stop), a limit trip that holds or stops the box, a fault. Another box's
raise, read at the top of each tick, holds this box and latches a fault here
("station hold: box A e-stop") when the station holds all its boxes; that
latch never raises the word again (no ping-pong between boxes).

The write is not fsynced on the caller's thread (a process killed with
``kill -9`` leaves the page cache, so the file is there for its successor); a
writer thread fsyncs it shortly after, for a power loss.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from control_worker.hardware.daq import Pressure
from control_worker.limits import LimitAction, LimitViolation
from control_worker.worker.errors import CommandError

log = logging.getLogger(__name__)

STATE_FILE = "safety-state.json"
STATE_VERSION = 1
PRESSURE_ORDER = {Pressure.OFF: 0, Pressure.LOW: 1, Pressure.HIGH: 2}


@dataclass
class Restart:
    """How this worker started: after a clean shutdown, or not, and what it restored."""

    unclean: bool = False               # the previous worker did not shut down cleanly
    reason: str = ""                    # why this worker holds, "" when it does not
    latched: list[str] = field(default_factory=list)    # the trips restored, described
    previous_pid: int = 0

    def to_dict(self) -> dict:
        return {"unclean": self.unclean, "reason": self.reason, "latched": list(self.latched),
                "previous_pid": self.previous_pid}


class StateFile:
    """The authority's state on disk: written atomically, fsynced off the caller's thread."""

    def __init__(self, path: Path):
        self.path = path
        self._lock = threading.Lock()       # one writer at a time (reading thread, loop thread)
        self._dirty = threading.Event()
        self._closed = False
        self.failure = ""                   # why the last write failed ("" when written)
        self._syncer = threading.Thread(target=self._sync_loop, daemon=True, name="worker-safety-sync")
        self._syncer.start()

    def read(self) -> dict | None:
        """The last state written, or None (no file, or one that cannot be read: logged)."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.error("safety state %s unreadable (%s): starting as after an unclean exit", self.path, exc)
            return {"running": True, "unreadable": str(exc)}
        try:
            state = json.loads(text)
            if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
                raise ValueError("not a safety state of this version")
        except ValueError as exc:
            log.error("safety state %s damaged (%s): starting as after an unclean exit", self.path, exc)
            return {"running": True, "unreadable": str(exc)}
        return state

    def write(self, state: dict) -> None:
        data = json.dumps({"version": STATE_VERSION, **state}, sort_keys=True).encode()
        tmp = self.path.with_name(self.path.name + ".tmp")
        with self._lock:
            try:
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                try:
                    os.write(fd, data)
                finally:
                    os.close(fd)
                os.replace(tmp, self.path)
            except OSError as exc:
                if not self.failure:
                    log.error("cannot write the safety state %s: %s", self.path, exc)
                self.failure = f"the safety state cannot be written: {exc}"
                return
            self.failure = ""
        self._dirty.set()

    def _sync_loop(self) -> None:
        while not self._closed:
            self._dirty.wait(1.0)
            if self._dirty.is_set():
                self._dirty.clear()
                self._sync()

    def _sync(self) -> None:
        with self._lock:
            try:
                fd = os.open(self.path, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
                fd = os.open(self.path.parent, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            except OSError:
                pass                        # the next write reports a failing disk

    def close(self) -> None:
        self._closed = True
        self._dirty.set()
        self._syncer.join(timeout=2.0)
        self._sync()


class SafetyAuthority:
    """Decides whether pressure may rise and whether motion may start or go on.

    Parameters
    ----------
    state_dir : Path
        Where the state file lives (the worker's journal directory).
    daq : callable returning the worker's DAQ
        The DAQ whose e-stop it trips (a callable: the worker may replace it).
    """

    def __init__(self, state_dir: Path, daq):
        self._daq = daq
        self.estop = False
        self.estops = 0                 # e-stops latched, ever: a pressure request watches it change
        self._estops_acted = 0          # e-stops the loop has ended the plan for
        self.fault = ""                 # "", "fault" or "e-stop": the phase while latched
        self.fault_reason = ""
        self.watchdog_holding = False
        self.heartbeat_seen = False
        self.restart = Restart()
        self._file = StateFile(Path(state_dir) / STATE_FILE)
        self._limits_state: dict = {"events": [], "widened": []}
        self._stopped = False
        self._key: tuple = ()
        self.station = None             # a StationMember in a station: the hold word
        self.restored = self._file.read()

    # ---- start-up ----------------------------------------------------------------------
    def start(self, runner, restart_pressure: Pressure) -> None:
        """Take over from the previous worker's state: restore its latches into ``runner``
        and, after an unclean exit or with latches, hold (pressure lowered to at most
        ``restart_pressure``). Then mark the state as owned by a running worker."""
        state = self.restored or {}
        unclean = bool(state.get("running"))
        latched = state.get("limits") or {"events": [], "widened": []}
        described = []
        try:
            runner.limits.restore_latched(latched)
            described = [e.describe() for e in runner.limits.latched]
        except (ValueError, TypeError, KeyError) as exc:
            log.error("the previous worker's latched trips cannot be restored (%s): holding", exc)
            described = [f"unrestorable latched trips ({exc})"]
            unclean = True
        runner.stopped = runner.stopped or bool(state.get("stopped"))
        estop = bool(state.get("estop"))
        fault, fault_reason = state.get("fault", ""), state.get("fault_reason", "")
        self.restart = Restart(unclean=unclean, latched=described, previous_pid=int(state.get("pid", 0) or 0))
        reasons = []
        if state.get("unreadable"):
            reasons.append(f"the safety state file is damaged or unreadable ({state['unreadable']}): "
                           "taken as an unclean exit")
        elif unclean:
            reasons.append("the previous worker did not shut down cleanly (killed or crashed)")
        if estop:
            reasons.append("an e-stop was latched")
        elif fault:
            reasons.append(f"a fault was latched ({fault_reason or fault})")
        if described or runner.stopped:
            reasons.append(f"{len(described)} limit trip(s) were latched" if described else "it was stopped")
        if reasons:
            self.restart.reason = "restarted holding: " + "; ".join(reasons)
            if estop:
                self.estop, self.fault, self.fault_reason = True, "e-stop", self.restart.reason
                self._daq().emergency_stop()
            else:
                self.fault, self.fault_reason = "fault", self.restart.reason
            self._lower_pressure(Pressure.OFF if estop else restart_pressure)
            log.warning("%s", self.restart.reason)
        self.save(runner, force=True)

    def _lower_pressure(self, ceiling: Pressure) -> None:
        daq = self._daq()
        if PRESSURE_ORDER[daq.pressure] > PRESSURE_ORDER[ceiling]:
            log.warning("restarted: pressure %s lowered to %s", daq.pressure.value, ceiling.value)
            try:
                daq.set_pressure(ceiling)
            except RuntimeError as exc:
                log.error("could not lower the pressure to %s: %s; e-stop", ceiling.value, exc)
                daq.emergency_stop()

    # ---- the e-stop (the channel's reading thread) -------------------------------------
    def emergency_stop(self, runner) -> None:
        """Latch the e-stop now: flag, DAQ e-stop, the station's hold word (a new e-stop
        only), state file. Never waits for a lock another process or a command holds."""
        new = not self.estop
        self.estop = True
        self.estops += 1
        self.fault, self.fault_reason = "e-stop", "emergency stop"
        self._daq().emergency_stop()            # hydraulics off now, not at the next tick
        if new:
            self._raise_station("e-stop")
        runner.balanced = False                 # pressure off: a new safe start is needed
        self.save(runner, force=True)

    def estop_to_act_on(self) -> bool:
        """True once per e-stop latched since the loop last looked: end the plan."""
        if self._estops_acted != self.estops:
            self._estops_acted = self.estops
            return True
        return False

    # ---- pressure ------------------------------------------------------------------------
    def check_pressure(self, state: Pressure, runner=None) -> int:
        """Refuse a pressure rise to ``state`` while anything is latched (an e-stop, a
        fault, a limit trip or a stop of ``runner``); returns the e-stop count to hand
        to :meth:`confirm_pressure` once the DAQ request is out. (Lowering pressure is
        always allowed: the caller asks only for a rise.)"""
        if state is not Pressure.OFF:
            self._refuse_if_latched()
            if runner is not None and (runner.stopped or runner.limits.latched):
                raise CommandError("stopped", "pressure rises only with no limit trip latched: fault_reset first"
                                   + "".join(f"; {e.describe()}" for e in runner.limits.latched))
        return self.estops

    def confirm_pressure(self, state: Pressure, estops_before: int) -> None:
        """After the DAQ request: an e-stop latched meanwhile must win, so trip the
        DAQ's e-stop again (it now comes after the request) and refuse."""
        if state is not Pressure.OFF and (self.estops != estops_before or self.estop):
            self._daq().emergency_stop()
            raise CommandError("e-stop", "an e-stop arrived while pressure was being switched: pressure is off")

    # ---- motion ------------------------------------------------------------------------
    def check_motion(self, runner, heartbeat_required: bool) -> None:
        """Refuse a new motion: a fault, an e-stop, the watchdog, a trip latched or a stop."""
        self._refuse_if_latched()
        if self.watchdog_holding or (heartbeat_required and not self.heartbeat_seen):
            raise CommandError("watchdog", "no backend heartbeat: nothing new starts")
        if runner.stopped:
            raise CommandError("stopped", "a limit stopped the controller; fault_reset before the next motion")
        latched = runner.limits.latched
        if latched:
            raise CommandError("stopped", "a limit trip is latched; fault_reset before the next motion: "
                               + "; ".join(e.describe() for e in latched))

    def _refuse_if_latched(self) -> None:
        if self.estop:
            raise CommandError("fault", "e-stop latched: switch pressure off and reset the fault first")
        if self.fault:
            raise CommandError("fault", f"holding ({self.fault_reason or self.fault}): reset the fault first")

    # ---- faults --------------------------------------------------------------------------
    def latch_fault(self, kind: str, reason: str, runner, raises: bool = True) -> bool:
        """Latch ``kind`` ("fault" or "e-stop") unless one is latched; True if new. A new
        fault raises the station's hold word unless ``raises`` is False (its cause raised
        it already)."""
        if self.fault:
            return False
        self.fault, self.fault_reason = kind, reason
        if raises and kind == "fault":
            self._raise_station("fault")
        self.save(runner, force=True)
        return True

    # ---- the station ----------------------------------------------------------------------
    def tripped(self, error: Exception) -> bool:
        """A tick ended by ``error``: True for a limit trip that holds or stops the box, which
        raises the station's hold word, unless a fault or e-stop latched here already raised
        it (a dead plant's stale readings trip one channel after another); False otherwise."""
        if not isinstance(error, LimitViolation) or all(e.action is LimitAction.INDICATE for e in error.events):
            return False
        if not self.fault:
            self._raise_station("trip")
        return True

    def station_hold(self) -> str:
        """At the top of a tick: the other boxes' raises since the last tick. When the
        station holds all its boxes, the reason this box must hold now (the worker holds,
        then latches it as a fault that raises nothing: :meth:`latch_fault` with ``raises``
        False, the state file written after the hold); "" otherwise."""
        station = self.station
        if station is None:
            return ""
        raised = station.new_raises()
        if not raised or not station.link.hold_all:
            return ""
        return "station hold: " + "; ".join(r.describe() for r in raised)

    def _raise_station(self, kind: str) -> None:
        if self.station is not None:
            self.station.raise_hold(kind)

    def reset(self, runner, pressure: Pressure) -> None:
        """The operator's ``fault_reset``: refused after an e-stop until pressure is off."""
        if self.estop and pressure is not Pressure.OFF:
            raise CommandError("unsafe", "e-stop: pressure must be off before the reset")
        self.estop, self.fault, self.fault_reason = False, "", ""
        self._estops_acted = self.estops
        self.restart.reason = ""
        self.save(runner, force=True)

    # ---- persistence ----------------------------------------------------------------------
    def save(self, runner, force: bool = False) -> None:
        """Write the state if it changed (every tick asks: a cheap comparison)."""
        key = (self.estop, self.fault, runner.stopped, runner.limits.generation)
        if key == self._key and not force:
            return
        self._key = key
        self._file.write({"running": True, "pid": os.getpid(), "estop": self.estop, "fault": self.fault,
                          "fault_reason": self.fault_reason, "stopped": runner.stopped,
                          "limits": runner.limits.latched_state(), "written_at": time.time()})

    @property
    def write_failure(self) -> str:
        return self._file.failure

    def close(self, runner) -> None:
        """A clean shutdown: the latches stay on disk, marked as not running."""
        self._file.write({"running": False, "pid": os.getpid(), "estop": self.estop, "fault": self.fault,
                          "fault_reason": self.fault_reason, "stopped": runner.stopped,
                          "limits": runner.limits.latched_state(), "written_at": time.time()})
        self._file.close()
