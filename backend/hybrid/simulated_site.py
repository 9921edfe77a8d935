"""An experimental site in-process: the simulated box on its virtual clock.

``SimulatedSite`` is the ``ExperimentalSite`` of ``lbcb-om hybrid run``: the
simulated box with its controller (``control_worker.scenarios.start_box``:
auto-balanced, pressure low then high, settled) and a
``MixedModeController`` over it. Every step is a mixed-mode step (report
§5.3): the displacement-controlled DOFs ramp to their targets, the DOFs held
in load control iterate until their loads are within tolerance; with no DOF
in load control it is one ramp-hold step. The plant runs as fast as the
machine allows (the virtual clock), so the ramp-hold settings decide the
wall time of a run.

Hybrid steps are small (a prototype displacement increment times s_d: tenths
of a millimetre at the box), so the defaults ramp in 50 ms, converge with a
fast digital integrator and hold 10 ms. A 50 ms half-sine (Eq. 5.1) moves
at π/2 times its mean speed: an increment up to ~1.5 mm stays within the
fifth-scale actuators' rated 50 mm/s (the runner caps the command there too).

``simulated_site_factory()`` is the ``SiteFactory`` of the command line: a
simulated site for ``{"kind": "simulated"}``, the remote gateway clients of
``backend.hybrid.remote_sites`` for ``{"kind": "text" | "binary"}``, and a
refusal for ``{"kind": "local"}`` (only the backend has a local worker).
"""

from __future__ import annotations

import threading

import numpy as np
from pydantic import BaseModel

from backend.gateway.remote_box import DOF_COUNT, RemoteRefused
from backend.hybrid.experimental import ExperimentalSite, SiteStepResult
from control_worker.control.continuous import ContinuousSettings, ContinuousTest, Sample
from control_worker.control.faults import StepFault
from control_worker.control.mixed_mode import MixedModeController, MixedModeSettings, parse_modes
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import ControllerStopped
from control_worker.scenarios import measure_stiffness, start_box
from control_worker.simulation.config import SimulatedBoxConfig

#: Every ramp of a hybrid step unless the model overrides it: 50 ms ramp, the
#: digital integrator at 50 /s (a hybrid step's increment converges in ~20 ms
#: on the aluminium column), the tolerance test over 10 readings (LVDT noise σ 1.5 µm → 0.5 µm),
#: a 10 ms hold averaged for the measured pose and loads (Eq. 5.6).
#: How long :meth:`SimulatedSite.held_motion` watches a closed box hold, s of the virtual clock, and
#: the last part of it in which a box at rest moves no more (a box stopped mid-ramp comes to rest with
#: the servo's ~30 ms lag, 0.14 mm after a 15 mm/s ramp on the aluminium column, within 0.2 s).
HELD_CHECK_S = 0.5
HELD_FINAL_S = 0.1

HYBRID_RAMP_HOLD = RampHoldSettings(ramp_time_s=0.05, hold_time_s=0.01, integrator_gain_per_s=50.0,
                                    settle_window=10)


class SimulatedSite:
    """A simulated box driven through mixed-mode steps (an ``ExperimentalSite``).

    Parameters
    ----------
    box : SimulatedBoxConfig
        The plant: preset, specimen, sensors, seed.
    ramp_hold : RampHoldSettings
        Every ramp of a step (the directional and the iterative ramps), unless
        ``mixed_mode`` sets its own.
    mixed_mode : MixedModeSettings, optional
        The load iteration; default: the controller's defaults with ``ramp_hold``
        for both of its ramps.
    initial_stiffness : array_like, shape (6, 6), optional
        The first stiffness Jacobian at the control point (N/m, N/rad, N·m/m,
        N·m/rad); default: measured on the box by the stiffness probe
        (``control/stiffness_probe.py``), as a lab gets it, never the plant model's.
    """

    def __init__(self, box: SimulatedBoxConfig, ramp_hold: RampHoldSettings = HYBRID_RAMP_HOLD,
                 mixed_mode: MixedModeSettings | None = None, initial_stiffness=None):
        if mixed_mode is None:
            mixed_mode = MixedModeSettings(directional=ramp_hold, iterative=ramp_hold)
        self.box = box
        self.runner = start_box(box, ramp_hold)
        if initial_stiffness is None:
            measured = measure_stiffness(self.runner)
            if not measured.usable:
                raise ValueError("the stiffness probe measured no usable stiffness on the simulated box "
                                 f"({'; '.join(measured.warnings)}): give initial_stiffness in the model")
            initial_stiffness = measured.stiffness
        self.controller = MixedModeController(self.runner, initial_stiffness, mixed_mode)
        self.closed = False
        self._stepping = threading.Lock()         # a step (on a coordinator's thread) or the close

    def step(self, target, modes) -> SiteStepResult:
        """One mixed-mode step; ``RemoteRefused`` when the box refused it or a fault ended it.

        Parameters
        ----------
        target : sequence of 6 floats
            Per control-point DOF: displacement (m, rad) or load (N, N·m) by ``modes``.
        modes : sequence of 6 str
            ``"displacement"`` or ``"load"`` per DOF.

        Returns
        -------
        SiteStepResult
            The hold-averaged pose and loads, and the load iterations the step took.
        """
        with self._stepping:
            if self.closed:
                raise RemoteRefused("the simulated site is closed")
            try:
                target = np.asarray(target, dtype=float)
                if target.shape != (DOF_COUNT,) or not np.all(np.isfinite(target)):
                    raise ValueError(f"a target is {DOF_COUNT} finite numbers")
                chosen = parse_modes(modes)
                result = self.controller.run_step(target, chosen)
            except (StepFault, ControllerStopped, ValueError) as error:
                raise RemoteRefused(str(error)) from error
        return SiteStepResult(measured=result.measured.tolist(), loads=result.loads.tolist(),
                              converged=result.converged, iterations=result.iterations)

    def preload(self, target, modes, tolerance_ratio: float) -> SiteStepResult:
        """One mixed-mode step to ``target`` with each load DOF's tolerance tightened to
        ``tolerance_ratio`` of its target load (no looser than the controller's own): the
        held loads put on before a continuous test starts. ``RemoteRefused`` as :meth:`step`."""
        chosen = parse_modes(modes)
        target = np.asarray(target, dtype=float)
        tolerance = [min(t, max(tolerance_ratio * abs(target[i]), 1.0)) if m.value == "load" else t
                     for i, (t, m) in enumerate(zip(self.controller.settings.load_tolerance, chosen))]
        controller = self.controller
        tight = MixedModeController(self.runner, controller.stiffness,
                                    controller.settings.model_copy(update={"load_tolerance": tuple(tolerance)}))
        with self._stepping:
            if self.closed:
                raise RemoteRefused("the simulated site is closed")
            try:
                result = tight.run_step(target, chosen)
            except (StepFault, ControllerStopped, ValueError) as error:
                raise RemoteRefused(str(error)) from error
        controller.stiffness = tight.stiffness
        return SiteStepResult(measured=result.measured.tolist(), loads=result.loads.tolist(),
                              converged=result.converged, iterations=result.iterations)

    def continuous(self, modes, ticks_per_step: float, settings: ContinuousSettings) -> ContinuousSession:
        """A continuous test on this box (``control/continuous.py``), from where it is now, with
        the controller's K̃ and load-iteration bounds; the box moves once a target is posted."""
        if self.closed:
            raise RemoteRefused("the simulated site is closed")
        test = ContinuousTest(self.runner, self.controller.stiffness, modes, ticks_per_step, settings,
                              self.controller.settings)
        return ContinuousSession(self.runner, test)

    def stiffness(self) -> list[list[float]]:
        """The controller's stiffness Jacobian now (Broyden-updated, Eq. 5.9), 6×6."""
        return self.controller.stiffness.tolist()

    def close(self) -> None:
        """The box holds where it is; further steps are refused.

        A step in progress on another thread (a coordinator steps several sites at
        once) ends first; one this thread left unfinished (a Ctrl-C in it) ends now,
        the pistons held at their measured strokes (``StepRunner.cancel``).
        """
        with self._stepping:
            self.closed = True
            self.runner.cancel()

    def held_motion(self, seconds: float = HELD_CHECK_S) -> dict:
        """After :meth:`close`: the plant's true platform pose over ``seconds`` more of
        holding on the virtual clock (the simulation's own state, not the controller's
        readings), and what the controller is doing.

        Returns
        -------
        dict
            ``held_s``; ``phase`` (``"idle"``: holding); ``moved_m`` and ``moved_rad``, the
            largest change of a translation (m) and a rotation (rad) over that time;
            ``final_moved_m``, the same over its last ``final_s`` (:data:`HELD_FINAL_S`; at rest: ~0).
        """
        box, period = self.runner.daq.box, self.runner.daq.period_s
        final = min(HELD_FINAL_S, seconds)
        start = np.array(box.pose, dtype=float)
        self.runner.hold(max(0, round((seconds - final) / period)))      # refused while a motion runs
        late = np.array(box.pose, dtype=float)
        self.runner.hold(max(1, round(final / period)))
        end = np.array(box.pose, dtype=float)
        change = np.abs(end - start)
        return {"held_s": seconds, "phase": self.runner.phase, "moved_m": float(change[:3].max()),
                "moved_rad": float(change[3:].max()), "final_s": final,
                "final_moved_m": float(np.abs(end - late)[:3].max())}


class ContinuousSession:
    """A continuous test on a simulated box, ticked by its caller (the continuous coordinator,
    which ticks every site of a run on one clock).

    Attributes
    ----------
    test : ContinuousTest
        The trajectory: its samples, delays and load loop.
    """

    def __init__(self, runner, test: ContinuousTest):
        self.runner, self.test = runner, test
        self._started = False

    def post(self, target) -> None:
        """The next target (6, by the modes); the first starts the motion. Refusals as
        ``ContinuousTest.post_target`` (a limit, a bad target: nothing moves toward it)."""
        self.test.post_target(target)
        if not self._started:
            self.runner.start_trajectory(self.test)
            self._started = True

    def tick(self) -> Sample | None:
        """One tick of the box; the sample of a target reached in it, or None. A ``StepFault``
        (a limit trip, the trajectory's own fault) propagates: the box holds."""
        runner = self.runner
        runner.tick()
        runner.time_s = runner.daq.tick()
        return self.test.take_sample()

    def finish(self, max_ticks: int = 100_000) -> None:
        """No more targets: tick until the posted one is reached and the box holds there."""
        self.test.finish()
        for _ in range(max_ticks):
            if self.runner.activity is None:
                return
            self.tick()
        self.hold()

    def hold(self) -> None:
        """End the motion now: the box holds at its measured strokes."""
        self.runner.cancel()


def _overrides(settings: BaseModel | None) -> dict:
    """The fields a model file set (none when it left the section out)."""
    return {} if settings is None else settings.model_dump(exclude_unset=True)


def site_from_model(site, substructure) -> SimulatedSite:
    """A :class:`SimulatedSite` from a model file's ``{"kind": "simulated"}`` site.

    Parameters
    ----------
    site : backend.hybrid.model_file.SimulatedSite
        ``preset`` (the box) and ``specimen`` (a ``SpecimenModel``).
    substructure : backend.hybrid.model_file.ExperimentalSubstructureModel
        Its ``ramp_hold`` (the fields it sets, over :data:`HYBRID_RAMP_HOLD`; every
        ramp of a step), ``mixed_mode`` (the fields it sets; its own
        ``directional`` / ``iterative`` ramps, if given, win over ``ramp_hold``) and
        ``initial_stiffness`` (6×6 at the control point), when given.
    """
    box = SimulatedBoxConfig(preset=site.preset, specimen=site.specimen)
    ramp_hold = RampHoldSettings(**{**HYBRID_RAMP_HOLD.model_dump(), **_overrides(substructure.ramp_hold)})
    mixed_mode = MixedModeSettings(**{"directional": ramp_hold, "iterative": ramp_hold,
                                      **_overrides(substructure.mixed_mode)})
    return SimulatedSite(box, ramp_hold, mixed_mode, substructure.initial_stiffness)


def simulated_site_factory():
    """The command line's ``SiteFactory``: ``(site, substructure) -> ExperimentalSite``.

    ``simulated``: a :class:`SimulatedSite` (:func:`site_from_model`); ``text`` and
    ``binary``: ``backend.hybrid.remote_sites.remote_site_factory``; ``local`` is
    refused with a ``ValueError`` (it is the backend's own worker: run such a model
    from the backend).
    """

    def factory(site, substructure) -> ExperimentalSite:
        if site.kind == "simulated":
            return site_from_model(site, substructure)
        if site.kind in ("text", "binary"):
            from backend.hybrid.remote_sites import remote_site_factory
            return remote_site_factory(site)
        if site.kind == "local":
            raise ValueError(f"substructure {substructure.name!r}: a local site is the backend's own "
                             "worker; run this model from the backend (dashboard or API), not in-process")
        raise ValueError(f"substructure {substructure.name!r}: unknown site kind {site.kind!r}")

    return factory
