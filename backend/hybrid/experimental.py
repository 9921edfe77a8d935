"""Experimental substructures: a box's control point as part of the hybrid model.

An ``ExperimentalSite`` is anything with the surface of the gateway's
``RemoteBox`` that a coordinator needs: ``step(target, modes)`` to six
control-point DOFs ``[x, y, z, rx, ry, rz]`` in displacement or load control,
``stiffness()`` and ``close()``. Sites: the in-process simulated box
(``backend.hybrid.simulated_site``), a remote ``lbcb-om serve`` through either
gateway protocol (``backend.hybrid.remote_sites``), the backend's own worker.

An ``ExperimentalSubstructure`` maps its k global DOFs d onto the site through
a ``backend.gateway.mapping.Mapping`` (T, s_d, s_f, held loads; report §8.3.1,
§8.3.3)::

    target     u = s_d·T·d on displacement DOFs, the held load on load DOFs
    force      r = s_f·Tᵀ·F            (F = F^m − K_c·(u^m − u^t): the measured loads, Eq. 2.11)
    stiffness  K^I = s_f·s_d·Tᵀ·K_c·T  (K_c: K at the control point, held DOFs condensed)

so that the coordinator imposes the alpha-OS predictor displacement (Eq. 2.9)
and gets the restoring force back, corrected for the box's displacement error
with the initial stiffness (the I-modification, Eq. 2.11). A step the site refuses,
or one that does not converge, raises ``SiteStepFailed`` (a ``HybridStepFailed``
whose cause is at the site, so the step can be taken again once it is fixed):
nothing is committed and the box holds where the site left it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from backend.gateway.mapping import Mapping, condensed_stiffness
from backend.gateway.remote_box import DOF_COUNT, RemoteRefused, StepResult
from backend.hybrid.numerical import SiteStepFailed


class ExperimentalSite(Protocol):
    """A box that carries out control-point steps (the surface of ``RemoteBox``)."""

    def step(self, target, modes) -> StepResult:
        """Reach ``target`` (m, rad or N, N·m per ``modes``); ``RemoteRefused`` if not."""

    def stiffness(self) -> list[list[float]]:
        """The 6×6 stiffness at the control point (specimen units)."""

    def close(self) -> None:
        """Let the box go (it holds where it is)."""


@dataclass(frozen=True)
class SiteStepResult(StepResult):
    """A ``StepResult`` that also says how many load iterations the step took.

    Attributes
    ----------
    iterations : int
        Iterative ramps after the directional one (0 with no DOF in load control).
    """

    iterations: int = 0


class ExperimentalSubstructure:
    """A ``Substructure`` carried out on an ``ExperimentalSite``.

    Parameters
    ----------
    name : str
        The substructure's name in the model file.
    dof_indices : list of int
        Its global DOFs, indices into the model's ``dofs``, in the order of T's columns.
    site : ExperimentalSite
        The box that carries its steps; the substructure closes it.
    mapping : Mapping
        T (6×k), s_d, s_f and the held loads.
    initial_stiffness : array_like, shape (6, 6), optional
        K at the control point (specimen units); default ``site.stiffness()`` now.
    """

    def __init__(self, name: str, dof_indices: list[int], site: ExperimentalSite, mapping: Mapping,
                 initial_stiffness=None):
        if mapping.element_dofs != len(dof_indices):
            raise ValueError(f"substructure {name!r}: its mapping has {mapping.element_dofs} columns "
                             f"for {len(dof_indices)} global DOFs")
        k = np.array(site.stiffness() if initial_stiffness is None else initial_stiffness, dtype=float)
        if k.shape != (DOF_COUNT, DOF_COUNT) or not np.all(np.isfinite(k)):
            raise ValueError(f"substructure {name!r}: the initial stiffness must be a finite 6x6 matrix")
        self.name = name
        self.dof_indices = list(dof_indices)
        self.site = site
        self.mapping = mapping
        self._held = sorted(mapping.held_loads)
        self._control_stiffness = condensed_stiffness(
            k, ["load" if dof in self._held else "displacement" for dof in range(DOF_COUNT)])
        t = mapping.transform
        self._initial_stiffness = mapping.force_scale * mapping.displacement_scale * (
            t.T @ self._control_stiffness @ t)
        self._record: dict = {}

    def initial_stiffness(self) -> np.ndarray:
        """K^I over ``dof_indices`` (N/m): s_f·s_d·Tᵀ·K_c·T (:func:`condensed_stiffness`)."""
        return self._initial_stiffness.copy()

    def restoring_force(self, d) -> np.ndarray:
        """Impose the global displacement ``d`` (k,) on the box; return its restoring force (k,), N.

        The box reaches u^m, not exactly u^t = s_d·T·d: the measured loads F^m are
        brought back to the target by the I-modification (Eq. 2.11, at the control
        point, over every displacement-controlled DOF), F = F^m − K_c·(u^m − u^t),
        and the force is s_f·Tᵀ·F.

        Raises
        ------
        SiteStepFailed
            The site refused the step or it did not converge; nothing is committed.
        """
        target = np.array(self.mapping.control_target(d))
        result = self._reach(target, "the step")
        # remote sites do not say how many load iterations a step took
        iterations = result.iterations if isinstance(result, SiteStepResult) else 0
        return self.force_at(target, result.measured, result.loads, {"iterations": iterations})

    def force_at(self, target, measured, loads, extra: dict | None = None) -> np.ndarray:
        """The restoring force (k,), N, of the box at ``measured`` (6) carrying ``loads`` (6) for
        the control-point ``target`` (6): F = F^m − K_c·(u^m − u^t) (Eq. 2.11, a held DOF moving
        freely at its load), r = s_f·Tᵀ·F; recorded with ``extra`` as the last step's."""
        target = np.asarray(target, dtype=float)
        corrected = self.corrected_loads(target, measured, loads)
        self._record = {
            "target": [float(v) for v in target],
            "measured": [float(v) for v in measured],
            "loads": [float(v) for v in loads],
            "iterations": 0,
            "converged": True,
            **(extra or {}),
        }
        return self.mapping.element_force(corrected)

    def corrected_loads(self, target, measured, loads) -> np.ndarray:
        """F = F^m − K_c·(u^m − u^t) at the control point (Eq. 2.11; a held DOF moves freely at
        its load, so its error counts for nothing), 6 values."""
        error = np.asarray(measured, dtype=float) - np.asarray(target, dtype=float)
        error[self._held] = 0.0
        return np.asarray(loads, dtype=float) - self._control_stiffness @ error

    def return_to(self, d) -> None:
        """Bring the box back to the target of the global displacement ``d`` (k,): the step a
        rebuilt run takes first, to where its last committed step left the box; nothing is
        recorded.

        Raises
        ------
        SiteStepFailed
            The site refused it (e.g. beyond the step increment limits) or it did not converge.
        """
        self._reach(np.array(self.mapping.control_target(d)), "the step back to the last committed target")

    def _reach(self, target: np.ndarray, what: str) -> StepResult:
        try:
            result = self.site.step(target.tolist(), self.mapping.modes)
        except RemoteRefused as refusal:
            raise SiteStepFailed(f"{self.name}: the site refused {what}: {refusal.reason}") from refusal
        if not result.converged:
            raise SiteStepFailed(f"{self.name}: {what} did not converge; the box holds")
        return result

    def last_record(self) -> dict:
        """What the last committed step did at the box (JSON-safe, SI units); {} before any."""
        return dict(self._record)

    def close(self) -> None:
        self.site.close()
