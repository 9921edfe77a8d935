"""Hybrid runs in the backend: one at a time, in a thread of its own.

:class:`HybridRunEngine` carries out the actions of ``/api/hybrid/runs/{id}/…``
(the statuses and what each allows: :mod:`backend.services.hybrid_archive`):

- **start** builds the coordinator (``backend.hybrid.coordinator.build_simulation``)
  with the backend's sites (:func:`backend.services.hybrid_local_site.backend_site_factory`:
  the worker of the station's box it names for ``{"kind": "local", "box": ...}``; a box
  the station does not have refuses the start) and steps it in a thread;
  the stiffness each site reported for K^I is written into the saved model, so that
  a resumed run integrates with the same K^I; every committed step is stored with
  the coordinator's state in one transaction;
- **pause** lets the step in progress finish, then holds (the simulation stays in
  memory, the box where that step left it);
- **resume** continues a paused run, or rebuilds an interrupted or halted one
  (``HybridSimulation.restore`` with the stored state and history: numerical
  substructures replay their committed displacements; then, in the run's thread,
  ``return_sites`` brings each experimental site back to the target of the last
  committed step, one step checked against the limits like any other, before the
  next step; a simulated box in this process, or a binary site's session, is gone
  with the run's simulation, so such a run does not resume:
  :func:`hybrid_archive.not_rebuildable`);
- **abort** ends the run; a step in progress on the backend's box is held where it is.

A step an experimental site fails (refused by a limit, not converged, the control
worker restarted, a remote station lost, the operator no longer holding control)
leaves the run ``halted`` with the step, the substructure and the cause in words,
the box holding: it resumes once the cause is fixed. A step that would fail again
(a numerical substructure's model failed) or an error of the backend itself ends
it as ``failed``. Only one run may be running or paused at a time: it holds the box (every
box of a station: one coordinator at a time).
Stopping the backend withdraws the step in progress and leaves the run
``interrupted``; a backend that died leaves it ``running``, which the next start
marks ``interrupted`` (:func:`hybrid_archive.interrupt_running`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from backend.db.models import User
from backend.gateway.remote_box import RemoteRefused
from backend.hybrid.continuous import ContinuousRun
from backend.hybrid.coordinator import (HybridSimulation, HybridStepFailed, SiteFactory, SiteStepFailed, StepRecord,
                                       build_simulation)
from backend.hybrid.model_file import HybridModel
from backend.services import control
from backend.services import hybrid_archive as archive

log = logging.getLogger(__name__)

#: Committed steps the steps/s figure is averaged over.
PROGRESS_WINDOW = 20
#: How often a step on the backend's box checks that its operator still holds control, s.
CONTROL_CHECK_PERIOD_S = 0.25
#: Longest a backend shut-down waits for the step in progress to end, s.
STOP_TIMEOUT_S = 30.0

#: ``(withdrawn) -> SiteFactory``: the sites of one run; ``withdrawn()`` says why a step
#: on the backend's box must end now (None: it may go on).
SitesFor = Callable[[Callable[[], str | None]], SiteFactory]
Builder = Callable[[HybridModel, SiteFactory], HybridSimulation]


@dataclass
class _Active:
    """The run that holds the box: its simulation and the thread stepping it."""

    run_id: int
    user_id: int
    simulation: HybridSimulation | None = None
    thread: threading.Thread | None = None
    pause: threading.Event = field(default_factory=threading.Event)
    abort: threading.Event = field(default_factory=threading.Event)
    stamps: deque = field(default_factory=lambda: deque(maxlen=PROGRESS_WINDOW))
    stepping: bool = False              # its thread steps it (set and cleared under the engine's lock)
    in_control: bool = True
    control_checked_at: float = 0.0
    local_box: bool = False             # a substructure of its model is on the backend's own box
    returning: bool = False             # rebuilt: its sites go back to the last committed step first


class HybridRunEngine:
    """Starts, pauses, resumes and aborts hybrid runs; steps the one that runs.

    Parameters
    ----------
    sessionmaker : callable
        Database sessions (the engine's thread opens its own).
    sites_for : callable
        ``(withdrawn) -> SiteFactory`` for each run (see :data:`SitesFor`).
    build : callable
        ``(model, site_factory) -> HybridSimulation``; the coordinator's
        ``build_simulation`` unless a test gives its own.
    """

    def __init__(self, sessionmaker, sites_for: SitesFor, build: Builder = build_simulation):
        self.sessionmaker = sessionmaker
        self.sites_for = sites_for
        self.build = build
        self._lock = threading.RLock()
        self._active: _Active | None = None
        self._starting: _Active | None = None       # a run being built and launched (under the lock)
        self._stopping = False

    # ---- actions (each from a request's thread; the session is the request's) -----------------
    def start(self, session, user: User, run_id: int) -> dict:
        """Start a ``created`` run. Raises HybridRunRefused (nothing changed)."""
        with self._lock:
            run = archive.get_run(session, run_id)
            archive.require_action(session, run, "start")
            self._require_box_free(session, run_id)
            active = _Active(run_id, user.id)
            reported: dict[str, list[list[float]]] = {}
            try:
                active.simulation = self._build(active, archive.model_of(run), reported)
                if reported:
                    archive.pin_initial_stiffness(session, run, reported)
                self._launch(session, user, active, "start")
            except BaseException:
                self._release(active)                # its sites closed, the run still created
                raise
            finally:
                self._starting = None
            return self.view(session, run_id)

    def pause(self, session, user: User, run_id: int) -> dict:
        """Ask a running run to hold after the step in progress; it becomes ``paused`` then."""
        with self._lock:
            run = archive.get_run(session, run_id)
            archive.require_action(session, run, "pause")
            active = self._stepping(run_id)
            active.pause.set()
            archive.audit_action(session, user, run, "pause")
            return self.view(session, run_id)

    def resume(self, session, user: User, run_id: int) -> dict:
        """Continue a ``paused`` run, or an ``interrupted`` or ``halted`` one from its last committed step."""
        with self._lock:
            run = archive.get_run(session, run_id)
            archive.require_action(session, run, "resume")
            active = self._active
            if active is None or active.run_id != run_id or active.simulation is None:
                self._require_box_free(session, run_id)
                model = archive.model_of(run)
                archive.require_rebuildable(run, model)
                active = _Active(run_id, user.id, returning=True)
                try:
                    active.simulation = self._build(active, model)
                    if run.state is not None:
                        self._restore(active, run.state, archive.history(session, run_id))
                    self._launch(session, user, active, "resume")
                except BaseException:
                    self._release(active)
                    raise
                finally:
                    self._starting = None
                return self.view(session, run_id)
            active.user_id, active.in_control = user.id, True
            active.pause.clear()
            active.stamps.clear()
            self._launch(session, user, active, "resume")
            return self.view(session, run_id)

    def abort(self, session, user: User, run_id: int) -> dict:
        """End the run: a step in progress on the backend's box holds where it is."""
        with self._lock:
            run = archive.get_run(session, run_id)
            archive.require_action(session, run, "abort")
            active = self._active if self._active is not None and self._active.run_id == run_id else None
            if active is not None and active.stepping:
                active.abort.set()                   # the thread ends it as aborted
                archive.audit_action(session, user, run, "abort")
            else:
                if active is not None:
                    self._release(active)
                archive.set_status(session, run_id, "aborted", user=user, action="abort")
            return self.view(session, run_id)

    def local_box_run(self) -> int | None:
        """The run (starting, running or paused) whose model drives the backend's own box, or
        None: while there is one, no remote session may open (one controller at a time).

        Answered at once, without the engine's lock: ``start`` holds it while it builds the
        run's sites, and a site that is this station's own gateway opens a remote session
        whose opening asks this (it would wait for the lock until the gateway timed out).
        The starting run is set before its sites are built, so it is seen meanwhile."""
        for active in (self._starting, self._active):
            if active is not None and active.local_box:
                return active.run_id
        return None

    @property
    def stopping(self) -> bool:
        """The backend is stopping: no run starts, the one stepping ends after its step."""
        return self._stopping

    # ---- what the API shows --------------------------------------------------------------------
    def view(self, session, run_id: int) -> dict:
        """The run as the API shows it, with steps/s and the time remaining while it runs."""
        run = archive.get_run(session, run_id)
        session.refresh(run)
        return archive.public(run, self._progress(run.id, run.total_steps - run.step))

    def _progress(self, run_id: int, remaining: int) -> tuple[float | None, float | None]:
        active = self._active
        if active is None or active.run_id != run_id or not active.stepping or len(active.stamps) < 2:
            return None, None
        stamps = list(active.stamps)
        rate = (len(stamps) - 1) / max(stamps[-1] - stamps[0], 1e-9)
        return rate, remaining / rate

    def stop(self) -> None:
        """On shut-down: the step in progress is withdrawn and the run left ``interrupted``."""
        with self._lock:
            self._stopping = True
            active = self._active
        if active is not None and active.stepping:
            active.thread.join(STOP_TIMEOUT_S)
        with self._lock:
            if self._active is not None and not self._active.stepping:
                self._release(self._active)           # paused: resumable from the database

    # ---- the run's thread ----------------------------------------------------------------------
    def _drive(self, active: _Active) -> None:
        if active.simulation.model.continuous is not None:
            self._drive_continuous(active)
            return
        try:
            while True:
                ending = self._ending(active)
                if ending is not None:
                    self._finish(active, *ending)
                    return
                try:
                    if active.returning:
                        active.simulation.return_sites()
                        active.returning = False
                    record = active.simulation.step()
                except (HybridStepFailed, RemoteRefused) as exc:
                    self._finish(active, *self._failed(active, exc))
                    return
                with self.sessionmaker() as session:
                    archive.commit_step(session, active.run_id, record.to_dict(), active.simulation.state())
                active.stamps.append(time.monotonic())
        except Exception as exc:  # noqa: BLE001 - a bug or a database failure ends the run, logged
            log.exception("hybrid run %d failed", active.run_id)
            self._finish(active, "failed", f"{type(exc).__name__}: {exc}")

    def _drive_continuous(self, active: _Active) -> None:
        """The run as one continuous trajectory (``backend.hybrid.continuous``): every step stored
        as it is committed; a pause, an abort or the backend stopping ends the trajectory after
        the step in progress (the boxes hold at its target)."""
        try:
            try:
                if active.returning:
                    active.simulation.return_sites()
                    active.returning = False
                trajectory = ContinuousRun(active.simulation, active.simulation.model.continuous)

                def store(record: StepRecord) -> None:
                    with self.sessionmaker() as session:
                        archive.commit_step(session, active.run_id, record.to_dict(), active.simulation.state())
                    active.stamps.append(time.monotonic())

                trajectory.run(on_step=store, should_stop=lambda: self._ending(active) is not None)
            except (HybridStepFailed, RemoteRefused) as exc:
                self._finish(active, *self._failed(active, exc))
                return
            self._finish(active, *(self._ending(active) or ("done", None)))
        except Exception as exc:  # noqa: BLE001 - a bug or a database failure ends the run, logged
            log.exception("hybrid run %d failed", active.run_id)
            self._finish(active, "failed", f"{type(exc).__name__}: {exc}")

    def _failed(self, active: _Active, exc: Exception) -> tuple[str, str]:
        """The status and the words of a step that failed with ``exc``: aborted or interrupted
        when that is why; halted when the cause is at a site and the run can be rebuilt
        (it resumes once the cause is fixed); failed otherwise."""
        words = f"step {active.simulation.index + 1}: {exc}"
        if active.abort.is_set():
            return "aborted", words
        if self._stopping:
            return "interrupted", words
        if isinstance(exc, (SiteStepFailed, RemoteRefused)):
            why_not = archive.not_rebuildable(active.simulation.model)
            if why_not is None:
                return "halted", words
            return "failed", f"{words} (it cannot resume: {why_not})"
        return "failed", words

    def _ending(self, active: _Active) -> tuple[str, str | None] | None:
        """Why the run stops before its next step (status, error), or None to go on."""
        if active.abort.is_set():
            return "aborted", None
        if self._stopping:
            return "interrupted", "the backend stopped during the run"
        if active.pause.is_set():
            return "paused", None
        if active.simulation.done:
            return "done", None
        return None

    def _finish(self, active: _Active, status: str, error: str | None) -> None:
        with self._lock:
            active.stepping = False
            try:
                with self.sessionmaker() as session:
                    archive.set_status(session, active.run_id, status, error=error)
            except Exception:  # noqa: BLE001 - the thread's last act: logged
                log.exception("hybrid run %d: its status %s was not stored", active.run_id, status)
                status = "failed"
            if status != "paused":
                self._release(active)

    # ---- helpers -------------------------------------------------------------------------------
    def _require_box_free(self, session, run_id: int) -> None:
        if self._stopping:
            raise archive.HybridRunRefused("the backend is stopping")
        other = archive.other_active(session, run_id)
        if other is not None:
            raise archive.HybridRunRefused(f"hybrid run {other.id} is {other.status}: only one hybrid run at a "
                                           "time (abort it, or let it finish)")

    def _stepping(self, run_id: int) -> _Active:
        active = self._active
        if active is None or active.run_id != run_id or not active.stepping:
            raise archive.HybridRunRefused(f"hybrid run {run_id} is not stepping here")
        return active

    def _build(self, active: _Active, model: HybridModel,
               reported: dict[str, list[list[float]]] | None = None) -> HybridSimulation:
        """The simulation of ``model`` on this run's sites; ``reported`` gets the control-point
        stiffness each site gave a substructure whose model names none (its K^I, Eq. 2.11)."""
        sites = self.sites_for(lambda: self._withdrawn(active))
        active.local_box = any(getattr(getattr(sub, "site", None), "kind", None) == "local"
                               for sub in model.substructures)
        self._starting = active         # local_box_run sees it while the sites open, until it runs

        def recording(site_model, substructure):
            site = sites(site_model, substructure)
            if reported is not None and substructure.initial_stiffness is None:
                reported[substructure.name] = site.stiffness()
            return site

        try:
            simulation = self.build(model, recording)
        except (ValueError, OSError, RemoteRefused, HybridStepFailed) as exc:
            raise archive.HybridRunRefused(f"the run cannot start: {exc}") from None
        if model.continuous is not None:
            try:
                ContinuousRun(simulation, model.continuous)      # its sites can run continuously
            except ValueError as exc:
                simulation.close()
                raise archive.HybridRunRefused(f"the run cannot start: {exc}") from None
        return simulation

    def _restore(self, active: _Active, state: dict, history: list[dict]) -> None:
        try:
            active.simulation.restore(state, [StepRecord.from_dict(record) for record in history])
        except (ValueError, TypeError, HybridStepFailed) as exc:
            raise archive.HybridRunRefused(f"the run cannot resume: {exc}") from None

    def _launch(self, session, user: User, active: _Active, action: str) -> None:
        archive.set_status(session, active.run_id, "running", user=user, action=action)
        self._active = active
        active.stepping = True
        active.thread = threading.Thread(target=self._drive, args=(active,), daemon=True,
                                         name=f"hybrid-run-{active.run_id}")
        active.thread.start()

    def _release(self, active: _Active) -> None:
        try:
            if active.simulation is not None:
                active.simulation.close()
        except Exception:  # noqa: BLE001 - closing a site: logged, the run is over anyway
            log.exception("hybrid run %d: closing its simulation failed", active.run_id)
        active.simulation = None
        if self._active is active:
            self._active = None

    def _withdrawn(self, active: _Active) -> str | None:
        """Why a step on the backend's box must end now: the run aborted, the backend
        stopping, its operator no longer holding control; None to go on."""
        if active.abort.is_set():
            return "the hybrid run was aborted"
        if self._stopping:
            return "the backend is stopping"
        now = time.monotonic()
        if now - active.control_checked_at > CONTROL_CHECK_PERIOD_S:
            with self.sessionmaker() as session:
                holder = control.holder(session)
                active.in_control = holder is not None and holder.id == active.user_id
            active.control_checked_at = now
        if not active.in_control:
            return "the operator who started the hybrid run no longer holds control"
        return None
