"""Remote control by the gateway: the switch, the one remote holder, and the
worker commands a remote session may send (DESIGN §2, §9; report §5.4.3).

The gateway's calls come over its link (``backend/runtime/gateway_link.py``), the
switch over ``backend/api/routes/gateway.py``; both are thin: everything that can
refuse raises :class:`RemoteRefused` (the link's ``refused`` answer, 409 over HTTP
in ``backend/api/errors.py``: nothing was sent, nothing moved).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future

import numpy as np

from backend.api import commands
from backend.runtime.bridge import WorkerUnavailable
from backend.runtime.commit_writer import JOURNAL_LINGER_S
from backend.services import audit, runs
from control_worker.geometry import DOF_NAMES
from control_worker.worker.client import WorkerError
from control_worker.worker.shared_state import PHASES, SharedStateError

log = logging.getLogger(__name__)


class RemoteRefused(Exception):
    """A remote request the backend refuses; the box did not move for it."""


#: Worker phases in which a step is still under way.
MOVING_PHASES = frozenset({"balancing", "ramp", "converge", "hold", "mixed-iteration", "function-generator",
                           "continuous"})
#: Longest a remote step may take before the backend holds the box and refuses it, s.
STEP_TIMEOUT_S = 600.0
#: Sessions reported by a gateway older than this are not shown (the gateway is gone), s.
SESSIONS_STALE_S = 5.0
#: How long after an open the gateway's reports may still miss its session (a report taken
#: before the open was answered), s; after that a holder the gateway does not report is gone.
HOLDER_REPORT_GRACE_S = 5.0
#: How often a remote step's end is looked for in the worker's snapshot, s (a read costs µs).
POLL_PERIOD_S = 0.0005


class RemoteControl:
    """The backend's remote-control state: the switch, the holder, the gateway's report.

    Parameters
    ----------
    enabled : bool
        Initial state of the switch (``serve --remote-control``: enabled).
    token : str
        The gateway's per-start token.
    """

    def __init__(self, enabled: bool, token: str):
        self.enabled = enabled
        self.token = token
        self.holder: tuple[str, str] | None = None      # (client address, session id)
        self.holder_since = 0.0                         # time.monotonic() of the holder's open
        self.sessions: list[dict] = []
        self.sessions_at = 0.0
        self._lock = threading.Lock()

    def journal_linger_s(self) -> float:
        """How long the bridge's next journal entry may wait for a remote step's audit row to
        share its commit, s: :data:`~backend.runtime.commit_writer.JOURNAL_LINGER_S` while a
        remote session holds control (its next step comes within a few ms), else 0 (no row
        is coming, and a hybrid run's own commit must not wait for the entry's)."""
        return JOURNAL_LINGER_S if self.holder is not None else 0.0

    def report(self) -> dict:
        """For ``/api/health`` and ``GET /api/gateway``."""
        fresh = time.monotonic() - self.sessions_at < SESSIONS_STALE_S
        return {"remote_control": self.enabled,
                "holder": None if self.holder is None else {"client": self.holder[0], "session": self.holder[1]},
                "sessions": self.sessions if fresh else []}


def refuse(reason: str):
    """Raise :class:`RemoteRefused` with ``reason``."""
    raise RemoteRefused(reason)


def open_session(state, session, client: str, session_id: str, decide_by: float | None = None) -> dict:
    """A remote session takes remote control: refused while remote control is off, another
    session holds it, or a hybrid run drives the box (their steps would interleave).

    ``decide_by`` (``time.monotonic()``) is when the caller stops waiting for the answer: an
    open that could not be decided by then is refused with nothing recorded, so a gateway that
    gave up (and told its client so) never leaves a holder nobody knows of. Whether a hybrid
    run drives the box is asked outside the holder's lock (it may wait for a run's start);
    the holder is then checked again, and recorded, under it."""
    remote = state.remote_control
    with remote._lock:
        _check_may_open(remote)
    hybrid = state.hybrid_runs.local_box_run()
    if hybrid is not None:
        refuse(f"hybrid run {hybrid} drives the box (abort it or let it end first)")
    with remote._lock:
        _check_may_open(remote)
        if decide_by is not None and time.monotonic() > decide_by:
            log.warning("remote open of session %s from %s refused: not decided before its caller gave up",
                        session_id, client)
            refuse("the backend could not decide in time (try again)")
        remote.holder, remote.holder_since = (client, session_id), time.monotonic()
    audit_remote(state, session, "remote-open", "opened a session", {})
    return {"opened": True}


def _check_may_open(remote: RemoteControl) -> None:
    if not remote.enabled:
        refuse("remote control is not enabled")
    if remote.holder is not None:
        refuse(f"another remote session ({remote.holder[1]}) holds control")


def close_session(state, session, client: str, session_id: str) -> dict:
    """Remote session ``session_id`` of ``client`` gives remote control back (audited): only
    that session's hold is released, never another's (a late close of a session that never
    opened, or one that lost control since, leaves the present holder alone)."""
    holder = (client, session_id)
    closed = _release(state.remote_control, holder)
    if closed:
        audit_remote(state, session, "remote-close", "closed its session", {}, holder=holder)
    return {"closed": closed}


def _release(remote: RemoteControl, holder: tuple[str, str]) -> bool:
    """Release remote control if ``holder`` has it; whether it did."""
    with remote._lock:
        if remote.holder != holder:
            return False
        remote.holder = None
        return True


def undo_open(state, session, client: str, session_id: str, why: str) -> bool:
    """The answer to ``session_id``'s open never reached the gateway (``why``): the hold it
    recorded is undone (audited), as if refused. False when that session did not hold it."""
    holder = (client, session_id)
    undone = _release(state.remote_control, holder)
    if undone:
        log.warning("remote session %s from %s: open undone, %s", session_id, client, why)
        audit_remote(state, session, "remote-close", f"open undone: {why}", {"reason": why}, holder=holder)
    return undone


def withdraw(state, why: str) -> bool:
    """Control of the box changed hands without its holder's Release (``why``): remote control,
    which that holder switched on, is switched off, and a remote session holding it loses it (a
    step of its in flight ends: the box already holds). The new holder switches it on again if
    they mean to. Audited; False when it was off."""
    remote = state.remote_control
    with remote._lock:
        if not remote.enabled:
            return False
        remote.enabled = False
        holder, remote.holder = remote.holder, None
    with state.sessionmaker() as session:
        audit.record(session, "remote-control", f"remote control disabled: {why}", run=runs.open_run(session),
                     data={"enabled": False, "reason": why,
                           "session": None if holder is None else holder[1]})
    return True


def hold_remote(state, session, reason: str) -> dict:
    """The gateway asks the box to hold (an idle timeout, a client gone mid-step), audited."""
    holder = state.remote_control.holder
    if holder is not None:
        hold_worker(state, reason, by=_session_name(holder))
        audit_remote(state, session, "remote-hold", f"hold: {reason}", {"reason": reason})
    return {"holding": True}


def report_sessions(state, sessions: list[dict]) -> dict:
    """The gateway's open connections, for ``/api/health``; answers whether remote control is on.

    The report lists every connection the gateway has: a holder it does not list, once
    :data:`HOLDER_REPORT_GRACE_S` have passed since its open, is a session the gateway lost
    (killed and restarted by its supervisor, its client gone unseen). Its hold is released
    then (audited; the box already holds: no step of it can be under way without the
    gateway), so the next coordinator is not locked out."""
    remote = state.remote_control
    remote.sessions, remote.sessions_at = sessions, time.monotonic()
    reported = {(str(s.get("client")), str(s.get("session"))) for s in sessions}
    with remote._lock:
        lost = remote.holder
        if lost is None or lost in reported or time.monotonic() - remote.holder_since < HOLDER_REPORT_GRACE_S:
            lost = None
        else:
            remote.holder = None
    if lost is not None:
        log.warning("remote session %s from %s: released, no longer reported by the gateway", lost[1], lost[0])
        with state.sessionmaker() as session:
            audit_remote(state, session, "remote-close", "released: no longer reported by the gateway", {},
                         holder=lost)
    return {"enabled": remote.enabled}


def require_holder(remote: RemoteControl) -> None:
    if not remote.enabled:
        refuse("remote control is not enabled")
    if remote.holder is None:
        refuse("no remote session open")


def check_remote(state, target, modes) -> dict:
    """Whether a remote session's step to ``target`` would be accepted now (RemoteRefused if not)."""
    require_holder(state.remote_control)
    check_target(state, target, modes)
    return {"accepted": True}


def check_target(state, target, modes) -> None:
    """Refuse (RemoteRefused, nothing sent) a target outside the limits in force: the displacement
    band and the step increment from the present target on displacement DOFs, the load
    band on load DOFs, NaN/Inf, unknown modes."""
    if any(mode not in ("displacement", "load") for mode in modes):
        refuse("modes are displacement or load")
    values = np.array(target, dtype=float)
    if not np.all(np.isfinite(values)):
        refuse("target not finite")
    limits = _limits_in_force(state.worker_config)
    loaded = np.array([mode == "load" for mode in modes])
    lower = np.where(loaded, limits.load.lower, limits.displacement.lower)
    upper = np.where(loaded, limits.load.upper, limits.displacement.upper)
    outside = [f"{name}={value:.6g}" for name, value, lo, hi in zip(DOF_NAMES, values, lower, upper)
               if not lo <= value <= hi]
    if outside:
        refuse(f"target outside the limits: {', '.join(outside)}")
    steps = np.abs(values - np.asarray(present_target(state)))
    too_far = [f"{name} by {step:.6g}" for name, step, limit, load in
               zip(DOF_NAMES, steps, limits.increment_cartesian, loaded) if not load and step > limit]
    if too_far:
        refuse(f"step increment beyond the limits: {', '.join(too_far)}")


#: The limits of the last configurations asked about, by their identity (one per box of a
#: station; a few more when configurations are replaced). Kept small: old ones fall out first.
_limits_of: dict[int, tuple] = {}
_LIMITS_KEPT = 8
_limits_lock = threading.Lock()


def _limits_in_force(config):
    """``config.limit_settings()``, computed once per configuration: a preset's defaults cost
    ~1 ms (the load envelope's kinematics) and are asked twice a remote step. The worker's
    configuration is frozen and replaced whole when it changes, so its identity says when;
    the configuration is kept with its limits, so its identity is not reused meanwhile."""
    with _limits_lock:
        known = _limits_of.get(id(config))
    if known is None or known[0] is not config:
        known = (config, config.limit_settings())
        with _limits_lock:
            if len(_limits_of) >= _LIMITS_KEPT:
                _limits_of.pop(next(iter(_limits_of)))
            _limits_of[id(config)] = known
    return known[1]


def send(state, method: str, params: dict, while_waiting: Callable[[], None] | None = None):
    """A worker command the gateway's role allows; a refusal raises RemoteRefused (nothing moved).
    ``while_waiting`` is called once the command is out (``Bridge.call``)."""
    commands.authorize_gateway(method)
    try:
        return state.bridge.call(method, params, while_waiting=while_waiting)
    except WorkerError as exc:           # "<code>: <why>"; a plain refusal is its why alone
        refuse(exc.message if exc.code == "refused" else str(exc))
    except (WorkerUnavailable, TimeoutError) as exc:
        refuse(f"the control worker is not available ({exc})")


def hold_worker(state, reason: str, by: str = "the operator") -> None:
    """End the running step where it is (worker ``cancel``: the command holds), saying who
    (``by``) and why (``reason``) for the worker's log and its ``abort`` event."""
    try:
        send(state, "cancel", {"by": _one_line(by, 160), "reason": _one_line(reason, 256)})
    except RemoteRefused as exc:
        log.warning("remote hold (%s) not sent: %s", reason, exc)


def _one_line(text: str, limit: int) -> str:
    """``text`` as the worker's ``cancel`` takes it: printable, at most ``limit`` characters
    (a session id or a reason from a client is neither, necessarily; the hold goes out all the same)."""
    return "".join(c if c.isprintable() else "?" for c in text[:limit]) or "?"


def run_step(state, target, modes) -> dict:
    """One step to ``target``: sent to the worker as ``step`` (mixed when a mode is load),
    answered once the worker is idle again (converged) or has ended it (not converged).

    The step's audit row is written ahead: handed to the step path's one writer
    (``state.commit_writer``, :mod:`backend.runtime.commit_writer`: rows in order, committed
    with the journal entry of the step before, one commit) the moment the command is out,
    committed while the worker takes it and the box moves, and waited for before the answer
    goes out, so an answered step always has its committed row, and the commit's fsync costs
    the step only what outlasts the motion. Handed over after the command is sent, not
    before: the writer's ORM work holds the GIL for 1-2 ms, and the command then waited for
    it (p95 of the command's way to the worker 2.1 ms). A refused step gets a second row
    saying why."""
    remote = state.remote_control
    require_holder(remote)
    check_target(state, target, modes)
    params = step_params(target, modes)
    holder = remote.holder
    written: list[Future] = []

    def write_ahead() -> None:
        written.append(_audit_written_ahead(state, holder, "step", {"method": "step", "params": params}))
    try:
        return step_until_ended(state, params, lambda: None if remote.holder else "remote control withdrawn",
                                while_waiting=write_ahead, by=_session_name(holder))
    except RemoteRefused as exc:
        if not written:                 # refused before it was sent: the step's row all the same
            write_ahead()
        written.append(_audit_written_ahead(state, holder, f"step refused: {exc}",
                                            {"method": "step", "params": params, "refused": str(exc)}))
        raise
    finally:
        for future in written:
            future.result()


def _session_name(holder: tuple[str, str]) -> str:
    """Who a remote session's hold is by, in the worker's log: ``remote session <id>``."""
    return f"remote session {holder[1]}"


def step_params(target, modes, settings: dict | None = None) -> dict:
    """The worker's ``step`` parameters: the target, the DOFs in load control, ramp-hold ``settings``."""
    params = {"target": list(target), "load_axes": [name for name, mode in zip(DOF_NAMES, modes) if mode == "load"]}
    if settings is not None:
        params["settings"] = settings
    return params


def step_until_ended(state, params: dict, withdrawn: Callable[[], str | None],
                     while_waiting: Callable[[], None] | None = None, by: str = "the backend",
                     starts_at_s: float = 0.0) -> dict:
    """Send ``step`` with ``params`` (checked by the caller) and wait until the worker ended it:
    ``measured``, ``loads``, ``averaged``, ``converged`` (idle again, not ended early
    meanwhile), ``phase``, ``stiffness`` (the Jacobian the step ended with, published in the
    same tick; None while none is known).

    ``measured`` and ``loads`` are the step's hold-averaged pose and loads (Eq. 5.6, §2.3.3),
    the numbers its journal record and the archive hold (``averaged`` true): the worker
    publishes them from the tick it records the step in, so the end's snapshot carries them.
    A step ended early has no hold: the end tick's readings then (``averaged`` false).

    The wait reads the worker's shared-memory snapshot (published every tick), not its
    command socket: a snapshot from the start's tick on shows the step running, so the
    first one that shows it ended is the end, and says how it ended: the worker counts
    the plans it ended early (a trip, a cancel, a fault, the e-stop).

    ``withdrawn`` is asked while the step runs: a reason, and the box holds (a cancel ``by``
    whoever sent the step) and the step is refused (RemoteRefused); the same after
    :data:`STEP_TIMEOUT_S`. ``while_waiting`` is called once the command is out (:func:`send`).
    ``starts_at_s``: a step that starts on a later tick of the station clock (``start_tick``)
    is not looked for before that time of the worker's clock (the station's)."""
    started = send(state, "step", params, while_waiting)
    deadline = time.monotonic() + STEP_TIMEOUT_S
    look_from = max(started["time"], starts_at_s)
    while True:
        snapshot = _snapshot(state)
        if snapshot["time"] >= look_from and PHASES[int(snapshot["phase"])] not in MOVING_PHASES:
            break
        reason = "step timed out" if time.monotonic() > deadline else withdrawn()
        if reason is not None:
            hold_worker(state, reason, by)
            refuse(f"the step did not end ({reason}); the box holds")
        time.sleep(POLL_PERIOD_S)
    phase = PHASES[int(snapshot["phase"])]
    converged = phase == "idle" and int(snapshot["interruptions"]) == started["interruptions"]
    pose, loads, stiffness = _measured_in(state, snapshot)
    averaged = False
    held = _held_in(snapshot, started["time"])
    if held is not None:
        pose, loads, averaged = held
    return {"measured": pose, "loads": loads, "averaged": averaged, "converged": converged, "phase": phase,
            "stiffness": stiffness}


def _held_in(snapshot: dict, started_s: float) -> tuple[list[float], list[float], bool] | None:
    """The pose and loads the journal record of the step started at ``started_s`` (the
    worker's clock) holds, and whether they are the hold's averages (else where a step ended
    early held), when ``snapshot`` carries that record; None otherwise (a step ended with no
    record)."""
    if float(np.asarray(snapshot["held_time"]).reshape(-1)[0]) < started_s:
        return None
    return (np.asarray(snapshot["held_displacement"], dtype=float).reshape(-1)[:6].tolist(),
            np.asarray(snapshot["held_load"], dtype=float).reshape(-1)[:6].tolist(),
            bool(np.asarray(snapshot["held_averaged"]).reshape(-1)[0]))


#: What a remote step's wait reads of each snapshot: whether it ended, and what it ended at.
_STEP_END_SIGNALS = ("time", "phase", "interruptions", "measured_displacement", "measured_load", "stiffness",
                     "held_displacement", "held_load", "held_time", "held_averaged")


def _snapshot(state, names: tuple[str, ...] = _STEP_END_SIGNALS) -> dict:
    """The latest snapshot's signals ``names`` (only those: a snapshot's every signal costs
    tens of µs, and a step's wait reads one every :data:`POLL_PERIOD_S`).

    A reader that fails (closed by another thread that re-attached after a worker restart,
    a writer that stalled) is asked for once more, fresh from the telemetry hub; a second
    failure is refused (RemoteRefused), in words."""
    failure = None
    for _attempt in range(2):
        reader = state.telemetry.reader()
        if reader is None:
            refuse("no telemetry from the control worker")
        try:
            return reader.snapshot(names=names)
        except SharedStateError as exc:
            failure = exc
    refuse(f"the control worker restarted or stalled: its state cannot be read ({failure})")


def present_target(state) -> list[float]:
    """The control point's commanded target (what the next step's increment is from), from the latest snapshot."""
    return np.asarray(_snapshot(state, ("cartesian_target",))["cartesian_target"], dtype=float).reshape(-1)[:6].tolist()


def measured(state) -> tuple[list[float], list[float], list[list[float]] | None]:
    """The control point's pose and loads and the stiffness Jacobian, from the latest snapshot
    (the stiffness None while none is known: see :func:`stiffness`)."""
    return _measured_in(state, _snapshot(state))


def stiffness(state) -> list[list[float]]:
    """The stiffness Jacobian a remote coordinator or a hybrid run starts from; refused
    (RemoteRefused) while none is known: never a guess from the plant model."""
    known = measured(state)[2]
    if known is None:
        refuse("no stiffness known: measure the specimen's initial stiffness (measure_stiffness) "
               "or enter mixed_mode.initial_stiffness in the configuration")
    return known


def _measured_in(state, snapshot: dict) -> tuple[list[float], list[float], list[list[float]] | None]:
    pose = np.asarray(snapshot["measured_displacement"], dtype=float).reshape(-1)[:6]
    loads = np.asarray(snapshot["measured_load"], dtype=float).reshape(-1)[:6]
    stiffness = np.asarray(snapshot["stiffness"], dtype=float).reshape(-1)[:36].reshape(6, 6)
    if not stiffness.any():                 # published once the worker has one (measured or its first mixed step)
        stiffness = state.worker_config.starting_stiffness()
    return pose.tolist(), loads.tolist(), None if stiffness is None else np.asarray(stiffness).tolist()


def _audit_written_ahead(state, holder: tuple[str, str] | None, what: str, data: dict):
    """A ``command`` audit row handed to the step path's writer; its future is done once committed."""
    return state.commit_writer.submit(
        lambda session: audit_remote(state, session, "command", what, data, holder=holder))


def audit_remote(state, session, kind: str, what: str, data: dict,
                 holder: tuple[str, str] | None = None) -> None:
    """An audit event naming the remote session and the client's address (``holder``'s, by
    default the present holder's), and the box when ``state`` is one box of a station of
    several (a :class:`~backend.runtime.station.BoxView`)."""
    holder = holder or state.remote_control.holder or ("?", "?")
    data = {**data, "client": holder[0], "session": holder[1]}
    box = getattr(state, "box", None)
    on_box = ""
    if box is not None and getattr(state.station, "several", False):
        data["box"] = box.id
        on_box = f" (box {box.id})"
    try:
        audit.record(session, kind, f"gateway {holder[0]} session {holder[1]}{on_box}: {what}",
                     run=runs.open_run(session), data=data)
    except Exception:  # noqa: BLE001 - an audit failure is logged, the command answered by the worker
        session.rollback()
        log.exception("the audit of a remote %s failed", kind)
