"""The hybrid coordinator: alpha-OS over the model and its substructures.

Each step (report §2.3.1, four phases): the predictor x̃_{n+1} (Eq. 2.9) is
imposed on every substructure through its global DOFs, their restoring forces
come back (Eq. 2.11) and are summed with the linear part's K·x̃, and the
corrector (Eqs. 2.12-2.15) commits the step with K^I = K + Σ K^I_substructure.
A substructure that refuses or fails raises ``HybridStepFailed`` and the
integrator commits nothing.

With more than one experimental substructure, their sites step concurrently, each
on a thread of its own (two piers on two boxes of a station take about one box's
time a step, not two), while the numerical substructures are computed meanwhile;
the forces are summed in the model's order once every substructure has answered.
A site that fails does not stop the others' steps of that hybrid step: each box
ends its own step and holds there (a failed step is never committed, and resume
brings every box back to the last committed target, ``return_sites``); the failure
raised says every substructure's that failed, in the model's order (a trip on one box
of a station holds the others: each then says its step did not converge).

Resume (``restore``): the integrator state comes from ``state()``; numerical
substructures replay the predictor displacements of the committed history, so
their hysteresis comes back exactly; experimental ones are not replayed: before
the next step, ``return_sites`` brings each box back to the target of the last
committed step (one step there, refused by the site's limits like any other), so
the step after a halt, a restart or a withdrawn step starts where the committed
history left the box.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from backend.hybrid.alpha_os import AlphaOS
from backend.hybrid.experimental import ExperimentalSite, ExperimentalSubstructure
from backend.hybrid.ground_motion import GroundMotion
from backend.hybrid.linear import rayleigh_damping
from backend.hybrid.model_file import (ExperimentalSubstructureModel, HybridModel, NumericalSubstructureModel,
                                       RayleighDamping, SiteModel, SubstructureModel)
from backend.hybrid.numerical import HybridStepFailed, NumericalSubstructure, SiteStepFailed, Substructure

__all__ = ["HybridSimulation", "HybridStepFailed", "SiteFactory", "SiteStepFailed", "StepRecord", "build_simulation",
           "run"]

#: Builds the site of an experimental substructure (H3: ``simulated_site_factory()``).
SiteFactory = Callable[[SiteModel, SubstructureModel], ExperimentalSite]


@dataclass
class StepRecord:
    """One committed step (SI units, lists over the global DOFs).

    Attributes
    ----------
    index : int
        The step number n+1 (1 = the first step), = steps committed after it.
    time_s : float
        index·Δt (s).
    displacement, velocity, acceleration : list of float
        x_{n+1} (m), v_{n+1} (m/s), a_{n+1} (m/s²), relative to the ground.
    restoring_force : list of float
        r_{n+1} (N), Eq. 2.12.
    ground_acceleration : list of float
        Each component's acceleration at t_{n+1} (m/s², scaled).
    substructures : dict
        Substructure name → its ``last_record()``.
    target_displacement : list of float
        x̃_{n+1} (m), the predictor imposed on the substructures (Eq. 2.9).
    indicators : dict
        A continuous run's error indicators at this step (``backend.hybrid.continuous``); {} in ramp-hold.
    """

    index: int
    time_s: float
    displacement: list[float]
    velocity: list[float]
    acceleration: list[float]
    restoring_force: list[float]
    ground_acceleration: list[float]
    substructures: dict = field(default_factory=dict)
    target_displacement: list[float] = field(default_factory=list)
    indicators: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-safe."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> StepRecord:
        """The record ``to_dict`` gave."""
        return cls(**data)


class HybridSimulation:
    """A hybrid model being integrated, one alpha-OS step per ``step()``.

    Parameters
    ----------
    model : HybridModel
        The validated model.
    substructures : list of Substructure
        In the model's order; the simulation closes them.

    Attributes
    ----------
    dofs : list of str
        The global DOF names.
    dt_s : float
        Δt (s).
    total_steps : int
        Steps in the run.
    index : int
        Steps committed so far.
    """

    def __init__(self, model: HybridModel, substructures: list[Substructure]):
        self.model = model
        self.dofs = list(model.dofs)
        self.dt_s = model.integrator.dt_s
        self.total_steps = model.total_steps()
        self.index = 0
        self.substructures = list(substructures)
        n = len(self.dofs)
        mass = model.mass_matrix()
        self._stiffness = model.stiffness_matrix()
        self._has_stiffness = bool(np.any(self._stiffness))
        initial = self._stiffness.copy()
        for sub in self.substructures:
            idx = np.array(sub.dof_indices)
            initial[np.ix_(idx, idx)] += sub.initial_stiffness()
        self.initial_stiffness = initial
        self.damping = _damping(model, mass, initial)
        components = model.ground_motion.components
        self.ground = GroundMotion([c.record() for c in components], [c.direction for c in components],
                                   mass, self.dt_s, self.total_steps)
        self.integrator = AlphaOS(mass, self.damping, initial, self.dt_s, model.integrator.alpha,
                                  force=self.ground.force(0))
        self._indices = [np.array(sub.dof_indices) for sub in self.substructures]
        self._numerical = [isinstance(sub, NumericalSubstructure) for sub in self.substructures]
        self._zero = np.zeros(n)
        self._left_at = np.zeros(n)          # x̃ of the last committed step (restore), for return_sites

    @property
    def done(self) -> bool:
        """Every step of the run committed."""
        return self.index >= self.total_steps

    def step(self) -> StepRecord:
        """One alpha-OS step (Eqs. 2.9-2.15).

        Raises
        ------
        HybridStepFailed
            The run is over, the integration diverged (a predictor not finite: nothing
            is sent to a site), or a substructure refused or failed (``SiteStepFailed``
            when the cause is at a site); the integrator commits nothing (substructures
            that already moved stay where they are).
        """
        x_pred = self.predict()
        return self.commit(x_pred, self._predictor_force(x_pred))

    def predict(self) -> np.ndarray:
        """x̃_{n+1}, the predictor of the next step (Eq. 2.9).

        Raises
        ------
        HybridStepFailed
            The run is over, or the predictor is not finite (the integration diverged).
        """
        if self.done:
            raise HybridStepFailed(f"the run is over: all {self.total_steps} steps are committed")
        x_pred, _ = self.integrator.predict()
        if not np.all(np.isfinite(x_pred)):
            raise HybridStepFailed(f"the integration diverged: the predictor displacement of step {self.index + 1} "
                                   "is not finite (the same state would diverge again)")
        return x_pred

    def linear_and_numerical_force(self, x_pred: np.ndarray) -> np.ndarray:
        """The linear part's K·x̃ plus every numerical substructure's force at x̃ (N), committing
        their states: what a continuous run adds its experimental forces to."""
        return self._predictor_force(x_pred, only_numerical=True)

    def commit(self, x_pred: np.ndarray, r_pred: np.ndarray, indicators: dict | None = None) -> StepRecord:
        """The corrector (Eqs. 2.12-2.15) with r̃ = ``r_pred`` at ``x_pred``: the step is committed."""
        next_index = self.index + 1
        self.integrator.correct(r_pred, self.ground.force(next_index))
        self.index = next_index
        it = self.integrator
        return StepRecord(
            index=next_index, time_s=next_index * self.dt_s,
            displacement=it.displacement.tolist(), velocity=it.velocity.tolist(),
            acceleration=it.acceleration.tolist(), restoring_force=it.restoring_force.tolist(),
            ground_acceleration=self.ground.accelerations[next_index].tolist(),
            substructures={sub.name: sub.last_record() for sub in self.substructures},
            target_displacement=x_pred.tolist(), indicators=dict(indicators or {}))

    def _predictor_force(self, x_pred: np.ndarray, only_numerical: bool = False) -> np.ndarray:
        """r̃ at x̃ (N): the linear part's K·x̃ plus every substructure's force (Eq. 2.11)."""
        r = self._stiffness @ x_pred if self._has_stiffness else self._zero.copy()
        chosen = [k for k, numerical in enumerate(self._numerical) if numerical or not only_numerical]
        forces = self._on_each(chosen, lambda sub, idx: sub.restoring_force(x_pred[idx]))
        for k in chosen:
            r[self._indices[k]] += forces[k]
        return r

    def _on_each(self, chosen: list[int], action: Callable) -> dict:
        """``action(substructure, its DOF indices)`` on the substructures ``chosen`` (indices in the
        model's order), each result by index. With more than one experimental substructure among
        them, each of those runs on a thread of its own while the others run here; every one is
        waited for, then a failure is raised naming each that failed in the model's order
        (``HybridStepFailed``; ``SiteStepFailed`` when every cause is at a site)."""
        outcomes: dict = {}
        sites = [k for k in chosen if not self._numerical[k]]
        threads = []
        if len(sites) > 1:
            for k in sites:
                thread = threading.Thread(target=lambda k=k: outcomes.__setitem__(k, self._outcome(k, action)),
                                          name=f"hybrid-site-{self.substructures[k].name}", daemon=True)
                thread.start()
                threads.append(thread)
        for k in chosen:
            if not threads or self._numerical[k]:
                outcomes[k] = self._outcome(k, action)
                if isinstance(outcomes[k], HybridStepFailed):
                    break                     # the step fails: the substructures after it are not stepped
        for thread in threads:
            thread.join()
        failures = [outcomes[k] for k in chosen if isinstance(outcomes.get(k), HybridStepFailed)]
        if len(failures) == 1:
            raise failures[0]
        if failures:                          # every cause said: a box's trip holds the station's others too
            at_sites = all(isinstance(failure, SiteStepFailed) for failure in failures)
            raise (SiteStepFailed if at_sites else HybridStepFailed)("; ".join(map(str, failures))) from failures[0]
        return outcomes

    def _outcome(self, k: int, action: Callable):
        """``action`` on substructure ``k``: its result, or the ``HybridStepFailed`` it failed with."""
        sub, numerical = self.substructures[k], self._numerical[k]
        try:
            return action(sub, self._indices[k])
        except HybridStepFailed as failure:
            return failure
        except Exception as error:  # a site's own error (a link lost): the step fails, the run holds
            failure = HybridStepFailed if numerical else SiteStepFailed
            wrapped = failure(f"{sub.name}: {type(error).__name__}: {error}")
            wrapped.__cause__ = error
            return wrapped

    def state(self) -> dict:
        """JSON-safe: what ``restore`` needs (index; x, v, a, r and f at that step)."""
        it = self.integrator
        return {"index": self.index, "d": it.displacement.tolist(), "v": it.velocity.tolist(),
                "a": it.acceleration.tolist(), "r": it.restoring_force.tolist(), "f_n": it.force.tolist()}

    def restore(self, state: dict, history: list[StepRecord]) -> None:
        """Resume at ``state`` on a fresh simulation of the same model.

        The numerical substructures replay ``history``'s predictor displacements
        of steps 1 … state["index"] (their hysteresis comes back); experimental
        ones are not moved.

        Raises
        ------
        ValueError
            This simulation has already stepped, or ``state`` and ``history`` do
            not fit the model; nothing changes.
        """
        if self.index != 0:
            raise ValueError("restore needs a fresh simulation (no step committed yet)")
        n = len(self.dofs)
        try:
            index = int(state["index"])
            vectors = {key: np.array(state[key], dtype=float) for key in ("d", "v", "a", "r", "f_n")}
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"state must have index, d, v, a, r and f_n: {error}") from None
        if not 0 <= index <= self.total_steps:
            raise ValueError(f"state index {index} is outside the run's 0-{self.total_steps} steps")
        if any(v.shape != (n,) or not np.all(np.isfinite(v)) for v in vectors.values()):
            raise ValueError(f"state vectors must be {n} finite values each")
        replay = [r for r in history if r.index <= index]
        if [r.index for r in replay] != list(range(1, index + 1)):
            raise ValueError(f"history must hold steps 1-{index} in order to resume at step {index}")
        if any(len(r.target_displacement) != n for r in replay):
            raise ValueError(f"history records need their {n} target displacements")
        for record in replay:
            self._predictor_force(np.array(record.target_displacement), only_numerical=True)
        it = self.integrator
        it.displacement, it.velocity, it.acceleration = vectors["d"], vectors["v"], vectors["a"]
        it.restoring_force, it.force = vectors["r"], vectors["f_n"]
        self.index = index
        self._left_at = np.array(replay[-1].target_displacement) if replay else np.zeros(n)

    def return_sites(self) -> None:
        """After ``restore``: each experimental substructure's box back to the target of the last
        committed step's predictor x̃ (Eq. 2.9; zero before the first), where that step left it
        (the sites concurrently when there are several, as in :meth:`step`).

        Raises
        ------
        SiteStepFailed
            A site refused the step back (beyond its step increment limits, say) or it did
            not converge; the integrator is untouched.
        """
        sites = [k for k, numerical in enumerate(self._numerical) if not numerical]
        self._on_each(sites, lambda sub, idx: sub.return_to(self._left_at[idx]))

    def close(self) -> None:
        """Close every substructure (experimental sites let their box go)."""
        for sub in self.substructures:
            sub.close()


def build_simulation(model: HybridModel, site_factory: SiteFactory | None = None) -> HybridSimulation:
    """The simulation of ``model``: substructures built, K^I and C assembled, M̂ factorised.

    Parameters
    ----------
    model : HybridModel
        The validated model.
    site_factory : SiteFactory, optional
        Builds each experimental substructure's site; without it a model with
        an experimental substructure is refused.

    Raises
    ------
    ValueError
        An experimental substructure and no site factory.
    """
    experimental = [s.name for s in model.substructures if isinstance(s, ExperimentalSubstructureModel)]
    if experimental and site_factory is None:
        raise ValueError(f"substructures {experimental} are experimental: this run has no site to "
                         f"carry them out (use lbcb-om hybrid run, or the backend's run control)")
    built: list[Substructure] = []
    try:
        for sub in model.substructures:
            built.append(_substructure(model, sub, site_factory))
        return HybridSimulation(model, built)
    except BaseException:
        for sub in built:
            sub.close()
        raise


def _substructure(model: HybridModel, sub: SubstructureModel, site_factory) -> Substructure:
    indices = model.dof_indices(sub.dofs)
    if isinstance(sub, NumericalSubstructureModel):
        return NumericalSubstructure(sub.name, indices, sub.specimen.build(), sub.to_mapping())
    site = site_factory(sub.site, sub)
    try:
        return ExperimentalSubstructure(sub.name, indices, site, sub.to_mapping(),
                                        initial_stiffness=sub.initial_stiffness)
    except BaseException:
        site.close()
        raise


def _damping(model: HybridModel, mass: np.ndarray, initial_stiffness: np.ndarray) -> np.ndarray:
    """C (N·s/m): the model's matrix, Rayleigh on (M, K^I), or zero."""
    damping = model.damping
    if damping is None:
        return np.zeros_like(mass)
    if isinstance(damping, RayleighDamping):
        spec = damping.rayleigh
        return rayleigh_damping(mass, initial_stiffness, spec.ratios, spec.periods_s, spec.modes)
    return np.array(damping, dtype=float)


def run(simulation: HybridSimulation, on_step: Callable[[StepRecord], None] | None = None,
        should_stop: Callable[[], bool] | None = None) -> list[StepRecord]:
    """Step ``simulation`` to its end (or until ``should_stop()``); the records of this call."""
    records = []
    while not simulation.done and not (should_stop is not None and should_stop()):
        record = simulation.step()
        records.append(record)
        if on_step is not None:
            on_step(record)
    return records
