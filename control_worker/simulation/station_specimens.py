"""One specimen loaded by several boxes of a station (the station's ``specimen``).

Every box answers with its relative pose (its true pose minus the pose it was
attached at, :meth:`SimulatedBox.relative_pose`: a small motion in the box's
frame) and receives the loads it applies to the specimen at its attachment, in
its frame. Motions and loads turn between a box's frame and the station's with
the box's :class:`~control_worker.station.frame.Frame` (T = diag(R, R)). A
detached box contributes zero motion: its attachment is taken as held where
its zero will be, and the loads there are computed but carried by nobody.

Two specimens (:func:`make_station_specimen`):

- **stiffness-matrix** (:class:`StiffnessMatrixStation`): linear elastic,
  loads_station = K·u_station over every box's six DOFs, rows in box order.
- **cantilever** (:class:`CantileverStation`): a column clamped at its base,
  box ``middle`` at the top of the lower segment, box ``top`` at the top of
  the upper one. The column's axis is the station's z axis with +z from the
  top toward the base, as a box above its specimen sees it (a box at the top
  placed with the identity rotation is today's box on its pier); the top box's
  position is the middle's plus the upper segment's length up the axis,
  ``p_top = p_middle − L_upper·ẑ``. Each segment is one of the pier models of
  :mod:`~control_worker.simulation.specimens` in that frame, with its own
  length (``L``, or ``height`` for the RC pier) and its own path-dependent
  state. The lower segment answers the middle's motion u_m. The upper one
  answers the top's motion relative to the middle attachment carried rigidly to
  the top: (t_top − t_m − θ_m × r, θ_top − θ_m) with r = −L_upper·ẑ from the
  middle to the top. Loads on the top = the upper's response (f, m); loads on
  the middle = the lower's response minus the upper's loads carried down to the
  middle point, (f, m + r × f). The whole column is in equilibrium and, with
  linear segments, its stiffness is symmetric and condenses to that of one
  column of the two lengths.

  Modelled: the segments' own nonlinearity (hysteresis, degradation, P-Δ and
  axial shortening of each from its own axial force), small motions and
  rotations. Not modelled: the column's mass and damping, an attachment's
  offset from the axis (both boxes hold the column at its axis), the middle
  box's clamp flexibility, large rotations (the rigid carry is linearised),
  the lower segment's P-Δ from the axial load the top box sends down (it
  reaches the middle box as a load, not the lower segment's axial force), and
  damage shared across the middle joint (each segment degrades alone). Every
  box of the station is the top or the middle.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from control_worker.simulation.specimens import make_specimen
from control_worker.station.config import CantileverSpecimen, StationConfig, StiffnessMatrixSpecimen
from control_worker.station.frame import Frame

# The field that is a pier model's length, per model.
SEGMENT_LENGTH_FIELDS = {"linear-beam-column": "L", "rc-pier": "height", "bolted-angle-column": "L"}
PLACEMENT_TOLERANCE_M = 1e-3


def _skew(r: np.ndarray) -> np.ndarray:
    """The matrix [r]× with [r]×·v = r × v."""
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


class _StationSpecimen:
    """What both station specimens share: the boxes' frames and the motions in station axes."""

    def __init__(self, frames: Mapping[str, Frame]):
        self.frames = dict(frames)
        self.ids = list(self.frames)

    def _motion(self, rel_poses: Mapping[str, np.ndarray | None], box_id: str) -> np.ndarray:
        """Box ``box_id``'s relative pose in the station's axes; zero while detached."""
        if box_id not in rel_poses:
            raise ValueError(f"no relative pose for box {box_id!r} (boxes: {', '.join(self.ids)})")
        u = rel_poses[box_id]
        if u is None:
            return np.zeros(6)
        u = np.asarray(u, dtype=float)
        if u.shape != (6,) or not np.isfinite(u).all():
            raise ValueError(f"box {box_id}'s relative pose is six finite values, got {u}")
        return self.frames[box_id].motion_to_station(u)

    def _to_boxes(self, loads_station: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {box_id: self.frames[box_id].motion_to_box(loads) for box_id, loads in loads_station.items()}

    def _in_box_frames(self, k_station: np.ndarray) -> np.ndarray:
        """A 6N×6N stiffness in the station's axes with each box's rows and
        columns turned into its frame: T_bᵀ·K_ba·T_a."""
        k = np.array(k_station, dtype=float)
        for b, box_b in enumerate(self.ids):
            for a, box_a in enumerate(self.ids):
                block = k[6 * b:6 * b + 6, 6 * a:6 * a + 6]
                block[:] = self.frames[box_b].transform.T @ block @ self.frames[box_a].transform
        return k

    def elastic_stiffness_matrix(self) -> np.ndarray:
        """The 6N×6N elastic stiffness over every box's DOFs (the virgin
        specimen's), in box order, each box's rows and columns in its frame."""
        return self._elastic.copy()

    def elastic_stiffness(self, box_id: str) -> np.ndarray:
        """Box ``box_id``'s 6×6 diagonal block, in its frame (what its hydraulics take)."""
        i = 6 * self.ids.index(box_id)
        return self._elastic[i:i + 6, i:i + 6].copy()


class StiffnessMatrixStation(_StationSpecimen):
    """A linear elastic specimen over every box's six DOFs: loads = K·u in the station's axes.

    Parameters
    ----------
    stiffness : array_like, shape (6N, 6N)
        Symmetric, rows and columns in the order of ``frames`` then
        ``[x, y, z, rx, ry, rz]`` (N/m, N/rad, N·m/m, N·m/rad).
    frames : mapping of box id to Frame
    """

    name = "stiffness-matrix"

    def __init__(self, stiffness, frames: Mapping[str, Frame]):
        super().__init__(frames)
        k = np.array(stiffness, dtype=float)
        n = 6 * len(self.ids)
        if k.shape != (n, n) or not np.isfinite(k).all():
            raise ValueError(f"the stiffness matrix of {len(self.ids)} box(es) is a finite {n}×{n} matrix")
        self.stiffness = k
        self._elastic = self._in_box_frames(k)


    def respond(self, rel_poses: Mapping[str, np.ndarray | None]) -> dict[str, np.ndarray]:
        """The loads (6,) on the specimen at every box, in each box's frame."""
        u = np.concatenate([self._motion(rel_poses, box_id) for box_id in self.ids])
        loads = self.stiffness @ u
        return self._to_boxes({box_id: loads[6 * i:6 * i + 6] for i, box_id in enumerate(self.ids)})

    def reset(self) -> None:
        """Linear: no state."""


class CantileverStation(_StationSpecimen):
    """A column clamped at its base loaded at its top and at the top of its lower
    segment by two boxes (module docstring: the geometry, what is modelled).

    Parameters
    ----------
    spec : CantileverSpecimen
    frames : mapping of box id to Frame
        The station's boxes: ``spec.top`` and ``spec.middle``, no others.

    Raises
    ------
    ValueError
        A segment's kind or params are invalid, a box is neither top nor middle,
        or the placements contradict the column's geometry by more than 1 mm.
    """

    name = "cantilever"

    def __init__(self, spec: CantileverSpecimen, frames: Mapping[str, Frame]):
        super().__init__(frames)
        others = sorted(set(self.ids) - {spec.top, spec.middle})
        if others:
            raise ValueError(f"the cantilever is loaded by its top ({spec.top}) and middle ({spec.middle}) "
                             f"boxes only; box(es) {', '.join(others)} hold no part of it")
        self.top, self.middle = spec.top, spec.middle
        self.lower = make_specimen(spec.segment, **spec.lower)
        self.upper = make_specimen(spec.segment, **spec.upper)
        length_field = SEGMENT_LENGTH_FIELDS[spec.segment]
        self.lower_length_m = float(getattr(self.lower.params, length_field))
        self.upper_length_m = float(getattr(self.upper.params, length_field))
        # From the middle attachment up the column to the top: r = −L_upper·ẑ.
        self._r = np.array([0.0, 0.0, -self.upper_length_m])
        expected = frames[self.middle].position + self._r
        off = float(np.linalg.norm(frames[self.top].position - expected))
        if off > PLACEMENT_TOLERANCE_M:
            raise ValueError(
                f"the cantilever's top box {self.top} is placed {off * 1e3:.1f} mm from the top of its upper "
                f"segment: it sits the upper {length_field} = {self.upper_length_m:.4f} m above the middle box "
                f"{self.middle} (at {np.round(expected, 4).tolist()} m, the column along the station's z, "
                f"+z toward the base)")
        # The rigid carry from the middle to the top: t_m + θ_m × r = t_m − [r]×·θ_m.
        self._carry = np.eye(6)
        self._carry[:3, 3:] = -_skew(self._r)
        self._carry_down = self._carry.T.copy()
        # Elastic: the upper's K_u on u_top − A·u_m, the lower's K_l on u_m.
        k_upper, a = self.upper.elastic_stiffness(), self._carry
        blocks = {(self.top, self.top): k_upper, (self.top, self.middle): -k_upper @ a,
                  (self.middle, self.top): -a.T @ k_upper,
                  (self.middle, self.middle): self.lower.elastic_stiffness() + a.T @ k_upper @ a}
        self._elastic = self._in_box_frames(np.block([[blocks[(b, c)] for c in self.ids] for b in self.ids]))


    def respond(self, rel_poses: Mapping[str, np.ndarray | None]) -> dict[str, np.ndarray]:
        """Advance both segments to the boxes' motions; the loads (6,) on the
        specimen at the top and the middle, in each box's frame."""
        u_top, u_mid = self._motion(rel_poses, self.top), self._motion(rel_poses, self.middle)
        upper = self.upper.respond(u_top - self._carry @ u_mid)
        # The upper's loads carried down to the middle: Aᵀ·(f, m) = (f, m + r × f).
        on_middle = self.lower.respond(u_mid) - self._carry_down @ upper
        return self._to_boxes({self.top: upper, self.middle: on_middle})

    def reset(self) -> None:
        """Both segments back to their virgin state."""
        self.lower.reset()
        self.upper.reset()


def make_station_specimen(config: StationConfig) -> StiffnessMatrixStation | CantileverStation:
    """The station's coupled specimen, built on its boxes' placements.

    Raises
    ------
    ValueError
        The station has no coupled specimen (each box its own), or the
        specimen does not fit the station (see each class).
    """
    spec = config.specimen
    frames = {box.id: Frame(box.placement) for box in config.boxes}
    if isinstance(spec, StiffnessMatrixSpecimen):
        return StiffnessMatrixStation(spec.stiffness, frames)
    if isinstance(spec, CantileverSpecimen):
        return CantileverStation(spec, frames)
    raise ValueError(f"station {config.name!r} has no coupled specimen: each box loads its own")

