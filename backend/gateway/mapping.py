"""From a remote element's basic DOFs to the box's control point, and back.

A coordinator's element (an OpenSees ``genericClient``, an OpenFresco
experimental element) has ``n`` basic DOFs ``d``; the box has six control-point
DOFs ``[x, y, z, rx, ry, rz]``. A mapping is a 6×n matrix T, a displacement
scale factor s_d and a force scale factor s_f (the coordinator's model may be at
prototype scale: report §8.3.1 scales displacement down before execution and
force up after), and the DOFs held in load control at a set value (report
§8.3.3: the RC pier's axial force held at the scaled gravity load)::

    control-point displacement  u = s_d·T·d
    element force               F_e = s_f·Tᵀ·F
    element stiffness           K_e = s_f·s_d·Tᵀ·K·T     (F_e = s_f·Tᵀ·K·s_d·T·d)

A held DOF's force does not follow the element's displacement, so its row and
column of K are left out of K_e (the element sees no stiffness along it).

The box lands within its servo tolerance of the target, not on it. What the
element is answered (``force``) is either the measurement, or the pair at the
trial (``corrected``, the default), the I-modification of Eq. 2.11 at the
control point with K the 6×6 Jacobian at the step's end (:func:`at_target`)::

    F = F^m + K_c·(u^t − u^m)    on the displacement-controlled DOFs (K_c: held DOFs condensed)
    u = u^t                      the displacement reported with it; held DOFs as measured

genericClient takes its force as the force at its trial displacement;
reporting the trial with it means a coordinator that corrects on its own
(OpenFresco's ``-iMod``) finds no error left to correct, not a second one.

Default (no file): a two-node element with one DOF per node drives x with
x = d₂ − d₁. A JSON file sets it (``lbcb-om serve --openfresco-map FILE``)::

    {"element_dofs": 2,
     "transform": {"x": [-1, 1]},          # rows of T by DOF name; absent rows are 0
     "displacement_scale": 0.05,           # s_d: control point m per element m
     "force_scale": 400.0,                 # s_f: element N per control point N
     "held_loads": {"z": 5000.0},          # N or N·m at the control point
     "force": "corrected",                 # or "measured" (default "corrected")
     "box": "A"}                           # the station's box the element drives (default A)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backend.gateway.remote_box import BOX_IDS, DOF_COUNT, FIRST_BOX

DOF_NAMES = ("x", "y", "z", "rx", "ry", "rz")
#: The largest element the binary protocol maps (its size header is bounded too).
MAX_ELEMENT_DOFS = 64
_KEYS = {"element_dofs", "transform", "displacement_scale", "force_scale", "held_loads", "force", "box"}
#: What a coordinator is answered: the pair at the trial (Eq. 2.11), or the measurement.
FORCE_ANSWERS = ("corrected", "measured")


class MappingError(ValueError):
    """A mapping that cannot be used: the message says what is wrong."""


@dataclass(frozen=True)
class Mapping:
    """T, the scale factors and the held load DOFs (see the module docstring).

    Parameters
    ----------
    transform : numpy.ndarray
        T, 6×n: control-point DOF per element basic DOF (dimensionless).
    displacement_scale : float
        s_d > 0, control-point m (rad) per element m (rad).
    force_scale : float
        s_f > 0, element N (N·m) per control-point N (N·m).
    held_loads : dict of int to float
        Control-point DOF index → load held in load control (N, N·m, at the box).
    force : str
        ``"corrected"``: the element is answered the force at its trial and the trial
        (:func:`at_target`); ``"measured"``: the measured force and displacement.
    box : str
        The station's box the element's steps go to (``"A"``, ``"B"`` or ``"C"``).
    """

    transform: np.ndarray
    displacement_scale: float = 1.0
    force_scale: float = 1.0
    held_loads: dict[int, float] = field(default_factory=dict)
    force: str = "corrected"
    box: str = FIRST_BOX

    def __post_init__(self):
        t = np.array(self.transform, dtype=float)
        if t.ndim != 2 or t.shape[0] != DOF_COUNT or not 1 <= t.shape[1] <= MAX_ELEMENT_DOFS:
            raise MappingError(f"transform must be 6 rows of 1-{MAX_ELEMENT_DOFS} coefficients")
        if not np.all(np.isfinite(t)):
            raise MappingError("transform coefficients must be finite")
        for name, value in (("displacement_scale", self.displacement_scale), ("force_scale", self.force_scale)):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise MappingError(f"{name} must be a finite number > 0")
        for dof, load in self.held_loads.items():
            if dof not in range(DOF_COUNT) or not math.isfinite(load):
                raise MappingError("held_loads: a DOF name and a finite load (N, N·m) each")
        if self.force not in FORCE_ANSWERS:
            raise MappingError(f"force must be {' or '.join(map(repr, FORCE_ANSWERS))}")
        if self.box not in BOX_IDS:
            raise MappingError(f"box must be a station box id ({', '.join(BOX_IDS)})")
        t.setflags(write=False)
        object.__setattr__(self, "transform", t)
        object.__setattr__(self, "held_loads", dict(self.held_loads))

    @property
    def element_dofs(self) -> int:
        """n, the element's number of basic DOFs."""
        return self.transform.shape[1]

    @property
    def modes(self) -> list[str]:
        """The control mode of each control-point DOF."""
        return ["load" if dof in self.held_loads else "displacement" for dof in range(DOF_COUNT)]

    def control_target(self, element_displacement, origin=None) -> list[float]:
        """u = u₀ + s_d·T·d, with each held DOF at its load instead (m, rad; N, N·m).

        ``origin`` u₀ is the control-point pose of the element's zero (default 0).
        """
        d = self._vector(element_displacement)
        target = self.displacement_scale * (self.transform @ d)
        if origin is not None:
            target = target + np.asarray(origin, dtype=float)
        for dof, load in self.held_loads.items():
            target[dof] = load
        return target.tolist()

    def element_force(self, control_loads) -> np.ndarray:
        """F_e = s_f·Tᵀ·F: the element's resisting force from the control-point loads."""
        return self.force_scale * (self.transform.T @ np.asarray(control_loads, dtype=float))

    def element_displacement(self, control_pose) -> np.ndarray:
        """d = T⁺·u/s_d: the element displacement that best explains the measured pose
        (least squares; exact along the DOFs T drives)."""
        return np.linalg.pinv(self.transform) @ np.asarray(control_pose, dtype=float) / self.displacement_scale

    def element_stiffness(self, control_stiffness) -> np.ndarray:
        """K_e = s_f·s_d·Tᵀ·K·T, with the held DOFs' rows and columns of K left out.

        A prototype at length scale λ (s_d = 1/λ, s_f = λ²) is λ times stiffer than its
        specimen."""
        k = np.array(control_stiffness, dtype=float)
        for dof in self.held_loads:
            k[dof, :] = 0.0
            k[:, dof] = 0.0
        return self.force_scale * self.displacement_scale * (self.transform.T @ k @ self.transform)

    def _vector(self, values) -> np.ndarray:
        d = np.asarray(values, dtype=float)
        if d.shape != (self.element_dofs,):
            raise MappingError(f"the element has {self.element_dofs} basic DOFs, got {d.size} values")
        return d


def default_mapping() -> Mapping:
    """Two nodes, one DOF each, driving x = d₂ − d₁."""
    t = np.zeros((DOF_COUNT, 2))
    t[0] = (-1.0, 1.0)
    return Mapping(transform=t)


def mapping_from_dict(spec) -> Mapping:
    """A ``Mapping`` from the JSON form of the module docstring; ``MappingError`` when wrong."""
    if not isinstance(spec, dict):
        raise MappingError("a mapping is a JSON object")
    unknown = set(spec) - _KEYS
    if unknown:
        raise MappingError(f"unknown keys: {', '.join(sorted(unknown))} (known: {', '.join(sorted(_KEYS))})")
    n = spec.get("element_dofs")
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_ELEMENT_DOFS:
        raise MappingError(f"element_dofs must be an integer 1-{MAX_ELEMENT_DOFS}")
    rows = spec.get("transform")
    if not isinstance(rows, dict) or not rows:
        raise MappingError('transform must be an object of rows by DOF name, e.g. {"x": [-1, 1]}')
    t = np.zeros((DOF_COUNT, n))
    for name, row in rows.items():
        if name not in DOF_NAMES:
            raise MappingError(f"transform: unknown DOF {name!r} (one of {', '.join(DOF_NAMES)})")
        if not isinstance(row, list) or len(row) != n or not all(_is_number(c) for c in row):
            raise MappingError(f"transform[{name!r}] must be {n} numbers")
        t[DOF_NAMES.index(name)] = row
    held = spec.get("held_loads", {})
    if not isinstance(held, dict) or not all(name in DOF_NAMES and _is_number(v) for name, v in held.items()):
        raise MappingError(f"held_loads must map DOF names ({', '.join(DOF_NAMES)}) to numbers (N, N·m)")
    scales = {key: spec.get(key, 1.0) for key in ("displacement_scale", "force_scale")}
    for key, value in scales.items():
        if not _is_number(value):
            raise MappingError(f"{key} must be a number")
    force = spec.get("force", "corrected")
    if force not in FORCE_ANSWERS:
        raise MappingError(f"force must be {' or '.join(map(repr, FORCE_ANSWERS))}")
    box = spec.get("box", FIRST_BOX)
    if box not in BOX_IDS:
        raise MappingError(f"box must be a station box id ({', '.join(BOX_IDS)}), not {str(box)[:16]!r}")
    return Mapping(transform=t, held_loads={DOF_NAMES.index(name): float(v) for name, v in held.items()},
                   displacement_scale=float(scales["displacement_scale"]), force_scale=float(scales["force_scale"]),
                   force=force, box=box)


def condensed_stiffness(stiffness, modes) -> np.ndarray:
    """K_c: the 6×6 stiffness the displacement-controlled DOFs see while the DOFs in load
    control move freely at constant load (static condensation K_dd − K_dl·K_ll⁻¹·K_ld);
    the load DOFs' rows and columns are zero.

    Raises
    ------
    MappingError
        K is not a finite 6×6 matrix, or its block over the load DOFs is singular.
    """
    k = np.array(stiffness, dtype=float)
    if k.shape != (DOF_COUNT, DOF_COUNT) or not np.all(np.isfinite(k)):
        raise MappingError("the stiffness must be a finite 6x6 matrix")
    loaded = [dof for dof in range(DOF_COUNT) if modes[dof] == "load"]
    free = [dof for dof in range(DOF_COUNT) if modes[dof] != "load"]
    k_free = k[np.ix_(free, free)]
    if loaded:
        try:
            k_free = k_free - k[np.ix_(free, loaded)] @ np.linalg.solve(k[np.ix_(loaded, loaded)],
                                                                         k[np.ix_(loaded, free)])
        except np.linalg.LinAlgError:
            raise MappingError("the stiffness over the DOFs in load control is singular") from None
    condensed = np.zeros((DOF_COUNT, DOF_COUNT))
    condensed[np.ix_(free, free)] = k_free
    return condensed


def at_target(target, modes, measured, loads, stiffness) -> tuple[np.ndarray, np.ndarray]:
    """The pose and loads at the target (the I-modification, Eq. 2.11, at the control point).

    On the displacement-controlled DOFs the pose is the target and the loads are
    F^m + K_c·(u^t − u^m) (:func:`condensed_stiffness`); the DOFs in load control keep
    their measured pose and load (their target is a load the box held).

    Parameters
    ----------
    target : sequence of 6 float
        The step's target (m, rad on displacement DOFs; N, N·m on load DOFs).
    modes : sequence of 6 str
        ``"displacement"`` or ``"load"`` per DOF.
    measured, loads : sequence of 6 float
        The step's measured pose (m, rad) and loads (N, N·m).
    stiffness : array_like, shape (6, 6)
        K at the control point (the Jacobian at the step's end).
    """
    moved = np.array([mode != "load" for mode in modes])
    pose = np.array(measured, dtype=float)
    error = np.where(moved, np.asarray(target, dtype=float) - pose, 0.0)
    corrected = np.asarray(loads, dtype=float) + condensed_stiffness(stiffness, modes) @ error
    pose[moved] = np.asarray(target, dtype=float)[moved]
    return pose, corrected


def load_mapping(path) -> Mapping:
    """Read a mapping JSON file (``--openfresco-map FILE``); ``MappingError`` names the file."""
    try:
        spec = json.loads(Path(path).read_text())
    except OSError as error:
        raise MappingError(f"{path}: cannot read: {error.strerror}") from error
    except json.JSONDecodeError as error:
        raise MappingError(f"{path}: not JSON: {error}") from error
    try:
        return mapping_from_dict(spec)
    except MappingError as error:
        raise MappingError(f"{path}: {error}") from error


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
