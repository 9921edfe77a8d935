"""Substructures: the protocol the coordinator steps, and the numerical one.

Every substructure connects to some global DOFs (``dof_indices``) and answers
the restoring force at an imposed displacement: the alpha-OS predictor x̃ of
Eq. 2.9 goes in, r̃ of Eq. 2.11 comes out (an experimental substructure
corrects for its displacement error there; a numerical one has none).

A ``NumericalSubstructure`` is a ``make_specimen`` pier model at specimen scale
behind a ``backend.gateway.mapping.Mapping`` (report §8.3.1): u = s_d·T·d,
r = s_f·Tᵀ·F, K^I = s_f·s_d·Tᵀ·K·T. Its DOFs held in load control (the pier's
axial force at the scaled gravity load, §8.3.3) are solved locally: with the
other DOFs at their targets, Newton on the elastic stiffness of the held DOFs
finds the displacement at which each held load is met. The specimen is
advanced in sub-steps no longer than ``max_substep`` so that its one-step
radial return stays accurate whatever the hybrid step's increment.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from backend.gateway.mapping import Mapping

DOF_COUNT = 6
#: Largest specimen increment per sub-step: m on translations, rad on rotations
#: (a tenth of the RC pier's 1.2 mm yield drift).
MAX_SUBSTEP = (1e-4, 1e-4, 1e-4, 1e-4, 1e-4, 1e-4)


class HybridStepFailed(RuntimeError):
    """A substructure refused or failed a step: the coordinator commits nothing."""


class SiteStepFailed(HybridStepFailed):
    """An experimental site refused a step, did not converge, or was lost: the cause is at the
    site (a limit, the worker, the link), so the step can be taken again once it is fixed."""


@runtime_checkable
class Substructure(Protocol):
    """What the coordinator needs from a substructure (SI units, global DOFs).

    Attributes
    ----------
    name : str
        As in the model file.
    dof_indices : list of int
        Its k global DOFs, indices into the model's ``dofs``.
    """

    name: str
    dof_indices: list[int]

    def initial_stiffness(self) -> np.ndarray:
        """(k, k) K^I over ``dof_indices`` (N/m, N·m/rad)."""

    def restoring_force(self, d: np.ndarray) -> np.ndarray:
        """Impose ``d`` (k,), commit, return the restoring force (k,), N; raises
        ``HybridStepFailed`` when the step is refused or fails."""

    def last_record(self) -> dict:
        """JSON-safe, what the last step did locally: ``{"target": [6], "measured": [6],
        "loads": [6], "iterations": int, "converged": bool}`` ({} before any step)."""

    def close(self) -> None:
        """Release what it holds."""


class NumericalSubstructure:
    """A specimen model computed in-process through a ``Mapping``.

    Parameters
    ----------
    name : str
        The substructure's name.
    dof_indices : list of int
        Its global DOFs, in the order of T's columns.
    specimen : control_worker.simulation.specimens.Specimen
        A virgin specimen (specimen scale, SI units).
    mapping : Mapping
        T (6×k), s_d, s_f and the held loads (N, N·m at the specimen).
    max_substep : sequence of 6 float, optional
        Largest specimen increment per sub-step (m, rad).
    load_tolerance : float, optional
        A held load is met within max(load_tolerance, 1e-9·|load|) (N, N·m).
    max_iterations : int, optional
        Newton iterations on the held DOFs before the step fails.
    """

    def __init__(self, name: str, dof_indices: list[int], specimen, mapping: Mapping,
                 max_substep=MAX_SUBSTEP, load_tolerance: float = 1e-3, max_iterations: int = 50):
        if mapping.element_dofs != len(dof_indices):
            raise ValueError(f"substructure {name!r}: its mapping has {mapping.element_dofs} columns "
                             f"for {len(dof_indices)} global DOFs")
        self.name = name
        self.dof_indices = list(dof_indices)
        self.specimen = specimen
        self.mapping = mapping
        self._held = np.array(sorted(mapping.held_loads), dtype=int)
        self._held_loads = np.array([mapping.held_loads[i] for i in self._held])
        free = [i for i in range(DOF_COUNT) if i not in mapping.held_loads]
        self._free = np.array(free, dtype=int)
        k = specimen.elastic_stiffness()
        self._k_held_inv = np.linalg.inv(k[np.ix_(self._held, self._held)]) if len(self._held) else None
        self._max_substep = np.array(max_substep, dtype=float)
        self._tolerance = float(load_tolerance)
        self._max_iterations = int(max_iterations)
        self._local_map = mapping.displacement_scale * mapping.transform
        self._force_map = mapping.force_scale * mapping.transform.T
        self._u = np.zeros(DOF_COUNT)
        self._record: dict = {}

    def initial_stiffness(self) -> np.ndarray:
        """K^I = s_f·s_d·Tᵀ·K_c·T (N/m), K_c the specimen's elastic stiffness with the
        held DOFs condensed out (they are free to move at their held load)."""
        k = self.specimen.elastic_stiffness()
        condensed = np.zeros((DOF_COUNT, DOF_COUNT))
        f, h = self._free, self._held
        kff = k[np.ix_(f, f)]
        if len(h):
            kff = kff - k[np.ix_(f, h)] @ self._k_held_inv @ k[np.ix_(h, f)]
        condensed[np.ix_(f, f)] = kff
        t = self.mapping.transform
        return self.mapping.force_scale * self.mapping.displacement_scale * (t.T @ condensed @ t)

    def restoring_force(self, d) -> np.ndarray:
        """Move the specimen to u = s_d·T·d (held DOFs at their loads); r = s_f·Tᵀ·F (N).

        Raises
        ------
        HybridStepFailed
            ``d`` not finite, the specimen refused it, or a held load was not met.
        """
        d = np.asarray(d, dtype=float)
        if d.shape != (len(self.dof_indices),) or not np.all(np.isfinite(d)):
            raise HybridStepFailed(f"{self.name}: the displacement must be {len(self.dof_indices)} finite values")
        target = self._local_map @ d
        try:
            path_end, _ = self._solve_held(target, self._u)
            end, iterations, loads = self._advance(target, path_end)
        except (ValueError, np.linalg.LinAlgError) as error:
            raise HybridStepFailed(f"{self.name}: the specimen model failed: {error}") from error
        commanded = end.copy()
        commanded[self._held] = self._held_loads
        self._record = {"target": commanded.tolist(), "measured": end.tolist(), "loads": loads.tolist(),
                        "iterations": iterations, "converged": True}
        return self._force_map @ loads

    def last_record(self) -> dict:
        """The last step at the specimen: target (held DOFs: their loads), displacement
        reached (m, rad), loads (N, N·m), Newton iterations on the held DOFs."""
        return dict(self._record)

    def close(self) -> None:
        """Nothing to release."""

    def _solve_held(self, target: np.ndarray, guess: np.ndarray) -> tuple[np.ndarray, int]:
        """The displacement with the free DOFs at ``target`` and each held load met,
        from the specimen's current state (``peek``: nothing changes), starting the
        held DOFs at ``guess``; and the Newton iterations it took."""
        u = target.copy()
        if not len(self._held):
            return u, 0
        u[self._held] = guess[self._held]
        for iteration in range(self._max_iterations + 1):
            error = self.specimen.peek(u)[self._held] - self._held_loads
            if np.all(np.abs(error) <= np.maximum(self._tolerance, 1e-9 * np.abs(self._held_loads))):
                return u, iteration
            u[self._held] -= self._k_held_inv @ error
        raise HybridStepFailed(f"{self.name}: held loads not met after {self._max_iterations} iterations")

    def _advance(self, target: np.ndarray, path_end: np.ndarray) -> tuple[np.ndarray, int, np.ndarray]:
        """Sub-step the specimen from its last displacement toward ``path_end``, then
        meet the held loads from the state the path left and commit there.

        Returns the displacement committed (6,), the Newton iterations of that
        last solve and the loads (6,).
        """
        start = self._u
        count = max(1, math.ceil(float(np.max(np.abs(path_end - start) / self._max_substep))))
        for i in range(1, count):
            self.specimen.respond(start + (path_end - start) * (i / count))
        end, iterations = self._solve_held(target, path_end)
        loads = self.specimen.respond(end)
        self._u = end
        return end, iterations, loads
