"""The backend's own boxes as a hybrid run's experimental sites (``{"kind": "local", "box": ...}``).

A local site names a box of the backend's station (``backend.runtime.station``; box A
by default, the one box of a station of one): its steps go to that box's worker, seen
through ``station.view`` as the application state of that box (its bridge, telemetry,
configuration and supervisor; remote control and the step path's writer the station's).
A box the station does not have is refused when the run is built (it does not start).

A hybrid run in the backend drives its worker the way a remote coordinator's step
does (:mod:`backend.services.remote_control`): the target is checked against the
limits in force before anything is sent, the worker's ``step`` is sent (mixed when
a DOF is held in load), and the answer comes once the worker is idle again. Any
refusal is a :class:`backend.gateway.remote_box.RemoteRefused` (the
``ExperimentalSite`` surface): nothing moved, or the box holds where it is.

The control worker may restart under a step (it was killed, it crashed): the
supervisor starts a new one, holding, and the telemetry hub re-attaches to its
shared memory, closing the reader a step's wait may still hold (a read from it is
made once more from the hub's present reader: ``remote_control``'s snapshot). A
step during which the worker process changed (:class:`WorkerWatch`) is refused
with "the control worker restarted; the box holds": the new worker knows nothing
of the step, so its snapshot must never end it as converged.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from backend.gateway.remote_box import RemoteRefused, StepResult
from backend.hybrid.simulated_site import simulated_site_factory
from backend.runtime.station import NoSuchBox, box_view
from backend.services import remote_control

#: The words of a step the control worker's restart ended.
WORKER_RESTARTED = "the control worker restarted; the box holds"
#: How long a step the worker's connection dropped under waits for the supervisor to see
#: whether the process ended, s (its socket closes a moment before it can be reaped).
WORKER_EXIT_SETTLE_S = 2.0


class WorkerWatch:
    """Whether the control worker process is still the one a step began with.

    Parameters
    ----------
    supervisor
        The backend's ``WorkerSupervisor`` (``pid``, ``state``), or None when the backend
        does not manage the worker: then any re-attach of the telemetry reader during
        the step (``reattached``, :class:`_StepTelemetry`) counts as a restart (the box
        holds rather than guess).
    """

    def __init__(self, supervisor):
        self.supervisor = supervisor
        self.pid = None if supervisor is None else supervisor.pid
        self.reattached = False

    def restarted(self) -> bool:
        """The worker died or another one runs since this watch began."""
        if self.supervisor is None:
            return self.reattached
        return self.supervisor.pid != self.pid or not self.supervisor.state.startswith("running")

    def restarted_after(self, settle_s: float) -> bool:
        """:meth:`restarted`, asked for up to ``settle_s`` until it says so."""
        deadline = time.monotonic() + settle_s
        while not self.restarted():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True


class _StepTelemetry:
    """The telemetry hub as one step reads it: notes (``watch.reattached``) when the hub
    hands out another reader than the step's first (it re-attached: the worker may have
    restarted)."""

    def __init__(self, hub, watch: WorkerWatch):
        self.hub, self.watch = hub, watch
        self._first = None

    def reader(self):
        reader = self.hub.reader()
        if reader is not None:
            if self._first is None:
                self._first = reader
            elif reader is not self._first:
                self.watch.reattached = True
        return reader


class _StepState:
    """The application's state for one step: its telemetry read through :class:`_StepTelemetry`."""

    def __init__(self, state, watch: WorkerWatch):
        self._state = state
        self.telemetry = _StepTelemetry(state.telemetry, watch)

    def __getattr__(self, name):
        return getattr(self._state, name)


class LocalSite:
    """An ``ExperimentalSite`` over the backend's worker.

    Parameters
    ----------
    state
        The application's state as the site's box sees it (:func:`box_state`: its bridge,
        telemetry, worker configuration and supervisor; the station's remote control).
    ramp_hold : dict, optional
        Ramp-hold settings of the worker's displacement steps (``RampHoldSettings``
        fields, e.g. ``{"ramp_time_s": 0.5}``); the worker's own when None. Mixed
        steps use the worker's mixed-mode settings.
    withdrawn : callable
        Asked before a step and while it runs: a reason (str) ends the step where it
        is (the box holds) and refuses it; None lets it go on.
    """

    def __init__(self, state, ramp_hold: dict | None = None,
                 withdrawn: Callable[[], str | None] = lambda: None):
        self.state = state
        self.ramp_hold = ramp_hold
        self.withdrawn = withdrawn

    def step(self, target, modes) -> StepResult:
        """One step to ``target`` (6 values: m, rad for displacement DOFs; N, N·m for load DOFs).

        Raises
        ------
        RemoteRefused
            Withdrawn, a remote coordinator holding the box, a target outside the
            limits, the worker refusing or away, the worker restarted, the step timed out.
        """
        watch = WorkerWatch(getattr(self.state, "supervisor", None))
        state = _StepState(self.state, watch)

        def withdrawn() -> str | None:
            return WORKER_RESTARTED if watch.restarted() else self.withdrawn()
        try:
            reason = self.withdrawn()
            if reason is not None:
                remote_control.refuse(reason)
            if self.state.remote_control.holder is not None:
                remote_control.refuse("a remote coordinator holds the box (gateway session open)")
            remote_control.check_target(state, target, modes)
            params = remote_control.step_params(target, modes, self.ramp_hold)
            answer = remote_control.step_until_ended(state, params, withdrawn)
            if watch.restarted():           # the new worker's snapshot said idle: not this step's end
                remote_control.refuse(WORKER_RESTARTED)
        except remote_control.RemoteRefused as exc:
            raise RemoteRefused(WORKER_RESTARTED if self._restarted(watch) else str(exc)) from None
        return StepResult(measured=answer["measured"], loads=answer["loads"], converged=answer["converged"])

    def _restarted(self, watch: WorkerWatch) -> bool:
        """Whether a refused step came of the worker's restart: the worker process changed or
        ended under it (its connection dropped, and the supervisor then sees it gone)."""
        if watch.restarted():
            return True
        return not self.state.bridge.connected and watch.restarted_after(WORKER_EXIT_SETTLE_S)

    def stiffness(self) -> list[list[float]]:
        """The mixed-mode controller's Jacobian at the control point (6×6, N/m, N·m/rad): the
        one measured or entered before its first mixed step; refused while none is known."""
        try:
            return remote_control.stiffness(self.state)
        except remote_control.RemoteRefused as exc:
            raise RemoteRefused(str(exc)) from None

    def close(self) -> None:
        """Nothing to release: the box holds where the last step left it."""


def box_state(state, box_id: str):
    """The application state as box ``box_id`` of the station sees it (``station.view``);
    ``state`` itself for box A of an application without a station.

    Raises
    ------
    ValueError
        The station has no box ``box_id`` (its message names the station's boxes).
    """
    try:
        return box_view(state, box_id)
    except NoSuchBox as exc:
        raise ValueError(str(exc)) from None


def backend_site_factory(state, withdrawn: Callable[[], str | None]):
    """The backend's ``SiteFactory`` for one hybrid run: a :class:`LocalSite` on the site's box
    for ``{"kind": "local", "box": ...}`` (with the substructure's ``ramp_hold``; its mixed steps
    use that box's mixed-mode settings; ``withdrawn`` as above; a box the station lacks is a
    ``ValueError`` naming the substructure), the command line's sites for the other kinds
    (``backend.hybrid.simulated_site.simulated_site_factory``)."""
    others = simulated_site_factory()

    def factory(site, substructure):
        if site.kind != "local":
            return others(site, substructure)
        try:
            on_box = box_state(state, site.box)
        except ValueError as exc:
            raise ValueError(f"substructure {substructure.name!r}: {exc}") from None
        ramp_hold = None if substructure.ramp_hold is None else substructure.ramp_hold.model_dump(mode="json")
        return LocalSite(on_box, ramp_hold, withdrawn)

    return factory
