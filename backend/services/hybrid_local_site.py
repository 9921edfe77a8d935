"""The backend's own box as a hybrid run's experimental site (``{"kind": "local"}``).

A hybrid run in the backend drives its worker the way a remote coordinator's step
does (:mod:`backend.services.remote_control`): the target is checked against the
limits in force before anything is sent, the worker's ``step`` is sent (mixed when
a DOF is held in load), and the answer comes once the worker is idle again. Any
refusal is a :class:`backend.gateway.remote_box.RemoteRefused` (the
``ExperimentalSite`` surface): nothing moved, or the box holds where it is.
"""

from __future__ import annotations

from collections.abc import Callable

from backend.gateway.remote_box import RemoteRefused, StepResult
from backend.hybrid.simulated_site import simulated_site_factory
from backend.services import remote_control


class LocalSite:
    """An ``ExperimentalSite`` over the backend's worker.

    Parameters
    ----------
    state
        The application's state (``app.state``: bridge, telemetry, worker configuration,
        remote control).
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
            limits, the worker refusing or away, the step timed out.
        """
        try:
            reason = self.withdrawn()
            if reason is not None:
                remote_control.refuse(reason)
            if self.state.remote_control.holder is not None:
                remote_control.refuse("a remote coordinator holds the box (gateway session open)")
            remote_control.check_target(self.state, target, modes)
            params = remote_control.step_params(target, modes, self.ramp_hold)
            answer = remote_control.step_until_ended(self.state, params, self.withdrawn)
        except remote_control.RemoteRefused as exc:
            raise RemoteRefused(str(exc)) from None
        return StepResult(measured=answer["measured"], loads=answer["loads"], converged=answer["converged"])

    def stiffness(self) -> list[list[float]]:
        """The mixed-mode controller's Jacobian at the control point (6×6, N/m, N·m/rad): the
        one measured or entered before its first mixed step; refused while none is known."""
        try:
            return remote_control.stiffness(self.state)
        except remote_control.RemoteRefused as exc:
            raise RemoteRefused(str(exc)) from None

    def close(self) -> None:
        """Nothing to release: the box holds where the last step left it."""


def backend_site_factory(state, withdrawn: Callable[[], str | None]):
    """The backend's ``SiteFactory`` for one hybrid run: a :class:`LocalSite` for
    ``{"kind": "local"}`` (with the substructure's ``ramp_hold``; its mixed steps use the
    worker's mixed-mode settings; ``withdrawn`` as above), the command line's sites for the other kinds
    (``backend.hybrid.simulated_site.simulated_site_factory``)."""
    others = simulated_site_factory()

    def factory(site, substructure):
        if site.kind != "local":
            return others(site, substructure)
        ramp_hold = None if substructure.ramp_hold is None else substructure.ramp_hold.model_dump(mode="json")
        return LocalSite(state, ramp_hold, withdrawn)

    return factory
