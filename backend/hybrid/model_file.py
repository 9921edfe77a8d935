"""The hybrid model file: one validated description of a hybrid simulation.

JSON or TOML (``load_model``); unknown keys are errors; paths inside (the
ground-motion records) are relative to the model file's folder and are saved
absolute (``model.model_dump(mode="json")``). The schema is
``HybridModel.model_json_schema()`` (docs/hybrid.md). SI units throughout: m,
rad, N, N·m, s, kg; accelerations m/s² (AT2 records are in g).

A substructure connects to some global DOFs (``dofs``) through a mapping with
the same convention and checks as ``backend.gateway.mapping``: rows of T by
local DOF name (x, y, z, rx, ry, rz) over the substructure's global DOFs,
u_local = s_d·T·d, F_global = s_f·Tᵀ·F_local, K_global = s_f·s_d·Tᵀ·K·T, and the
local DOFs held in load control (report §8.3.3), whose rows of T must be zero.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_serializer, field_validator,
                      model_validator)

from backend.gateway.mapping import DOF_NAMES, Mapping, MappingError, mapping_from_dict
from backend.hybrid import ground_motion
from backend.hybrid.alpha_os import ALPHA_MIN
from control_worker.control.continuous import ContinuousSettings
from control_worker.control.mixed_mode import MixedModeSettings
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import PRESETS
from control_worker.simulation.config import SpecimenModel
from control_worker.simulation.specimens import make_specimen

Matrix = list[list[float]]


class ModelFileError(ValueError):
    """A model file that cannot be used; the message says where and why."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RayleighSpec(_Strict):
    """ζ₁, ζ₂ at two periods (s) or at two mode numbers (1 = the longest period)."""

    ratios: tuple[float, float]
    periods_s: tuple[float, float] | None = None
    modes: tuple[int, int] | None = None

    @model_validator(mode="after")
    def _one_way(self):
        if (self.periods_s is None) == (self.modes is None):
            raise ValueError("rayleigh: give exactly one of periods_s and modes")
        if any(not 0 <= r < 1 for r in self.ratios):
            raise ValueError("rayleigh: ratios must be in [0, 1)")
        if self.periods_s is not None and (min(self.periods_s) <= 0 or self.periods_s[0] == self.periods_s[1]):
            raise ValueError("rayleigh: periods_s must be two different periods > 0 s")
        if self.modes is not None and (min(self.modes) < 1 or self.modes[0] == self.modes[1]):
            raise ValueError("rayleigh: modes must be two different mode numbers ≥ 1")
        return self


class RayleighDamping(_Strict):
    """C = a₀·M + a₁·K^I from two modal damping ratios (K^I: the model's stiffness
    plus every substructure's initial stiffness)."""

    rayleigh: RayleighSpec


class IntegratorModel(_Strict):
    """Alpha-OS (report Eqs. 2.3-2.15)."""

    dt_s: float = Field(gt=0, le=1.0, description="integration time step Δt, s")
    alpha: float = Field(ge=ALPHA_MIN, le=0.0, description="the report's α ∈ [−1/3, 0] (OpenSees: 1 + α)")
    steps: int | None = Field(None, ge=1, description="run this many steps instead of the whole record")

    @field_validator("alpha", mode="before")
    @classmethod
    def _stable(cls, value):
        if isinstance(value, (int, float)) and not ALPHA_MIN <= value <= 0.0:
            raise ValueError(f"alpha must be in [-1/3, 0] (report Eq. 2.8; OpenSees's AlphaOS "
                             f"takes 1 + alpha), got {value}")
        return value


class GroundMotionComponent(_Strict):
    """One component: a record, its scale and its influence vector."""

    file: Path = Field(description="the record; relative to the model file's folder")
    format: Literal["at2", "two-column"]
    units: Literal["g", "m/s2"] | None = Field(
        None, description="two-column only (default m/s2); AT2 records are in g")
    scale: float = Field(1.0, description="amplitude factor (report §8.3.2)")
    direction: list[float] = Field(description="influence vector ι over the global DOFs")
    baseline_correction: bool = Field(False, description="report §7.4.3: zero residual displacement")

    @field_validator("file")
    @classmethod
    def _resolve(cls, value: Path, info: ValidationInfo) -> Path:
        base = (info.context or {}).get("base_dir")
        path = Path(value).expanduser()
        if not path.is_absolute():
            path = (Path(base) if base is not None else Path.cwd()) / path
        path = path.resolve()
        if not path.is_file():
            raise ValueError(f"ground-motion file not found: {path}")
        return path

    def record(self) -> ground_motion.Record:
        """The record in m/s², scaled and (if asked) baseline-corrected."""
        record = ground_motion.read_record(self.file, self.format, self.units)
        if self.baseline_correction:
            record = ground_motion.baseline_correct(record)
        return ground_motion.Record(record.dt_s, record.acceleration_m_s2 * self.scale)


class GroundMotionModel(_Strict):
    """The earthquake: one to three components (e.g. two horizontal ones)."""

    components: list[GroundMotionComponent] = Field(min_length=1, max_length=3)


class MappingModel(_Strict):
    """T by local DOF name, the scale factors and the held loads (backend.gateway.mapping)."""

    transform: dict[str, list[float]]
    displacement_scale: float = Field(1.0, description="s_d: local m (rad) per global m (rad)")
    force_scale: float = Field(1.0, description="s_f: global N (N·m) per local N (N·m)")
    held_loads: dict[str, float] = Field(default_factory=dict, description="local DOF → held load, N or N·m")

    def to_mapping(self, element_dofs: int) -> Mapping:
        """The gateway's ``Mapping`` over ``element_dofs`` global DOFs."""
        return mapping_from_dict({"element_dofs": element_dofs, **self.model_dump()})


class NumericalSpecimen(_Strict):
    """A ``make_specimen`` model (control_worker.simulation.specimens), at specimen scale."""

    kind: Literal["linear-beam-column", "rc-pier", "bolted-angle-column"]
    params: dict[str, float] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _buildable(self):
        make_specimen(self.kind, **self.params)
        return self

    def build(self):
        """A fresh, virgin specimen."""
        return make_specimen(self.kind, **self.params)


class SimulatedSite(_Strict):
    """An in-process simulated box (H3's SimulatedSite)."""

    kind: Literal["simulated"]
    preset: str = "fifth-scale-left"
    specimen: SpecimenModel = SpecimenModel()

    @field_validator("preset")
    @classmethod
    def _known(cls, value: str) -> str:
        if value not in PRESETS:
            raise ValueError(f"unknown box preset {value!r}; one of {', '.join(PRESETS)}")
        return value


class LocalSite(_Strict):
    """A box of the backend's own station: its worker (box A, the one box of a station of one, by default)."""

    kind: Literal["local"]
    box: Literal["A", "B", "C"] = Field("A", description="the station's box the substructure runs on")


class RemoteSite(_Strict):
    """A remote ``lbcb-om serve`` gateway, by its text or binary protocol."""

    kind: Literal["text", "binary"]
    host: str = Field(min_length=1)
    port: int = Field(ge=1, le=65535)
    api_key: str | None = None


SiteModel = Annotated[Union[SimulatedSite, LocalSite, RemoteSite], Field(discriminator="kind")]


class _SubstructureBase(_Strict):
    name: str = Field(min_length=1, max_length=64)
    dofs: list[str] = Field(min_length=1, description="the global DOFs it connects to")
    mapping: MappingModel

    @model_validator(mode="after")
    def _mapping_fits(self):
        if len(set(self.dofs)) != len(self.dofs):
            raise ValueError(f"substructure {self.name!r}: dofs repeat")
        try:
            mapping = self.mapping.to_mapping(len(self.dofs))
        except MappingError as error:
            raise ValueError(f"substructure {self.name!r}: mapping: {error}") from None
        for dof in mapping.held_loads:
            if np.any(mapping.transform[dof] != 0.0):
                raise ValueError(f"substructure {self.name!r}: {DOF_NAMES[dof]} is held in load "
                                 f"control, so its row of transform must be zero (T maps it)")
        return self

    def to_mapping(self) -> Mapping:
        """The validated ``Mapping`` (T is 6 × len(dofs))."""
        return self.mapping.to_mapping(len(self.dofs))


class NumericalSubstructureModel(_SubstructureBase):
    """A pier model computed here, at specimen scale through the mapping."""

    kind: Literal["numerical"]
    specimen: NumericalSpecimen


class ExperimentalSubstructureModel(_SubstructureBase):
    """A box's control point: the site, and optionally its stiffness and control settings."""

    kind: Literal["experimental"]
    site: SiteModel
    initial_stiffness: list[list[float]] | None = Field(
        None, description="6×6 at the control point, specimen units (N/m, N/rad, N·m/m, N·m/rad)")
    ramp_hold: RampHoldSettings | None = None
    mixed_mode: MixedModeSettings | None = None

    @field_serializer("ramp_hold", "mixed_mode")
    def _only_what_was_set(self, settings: BaseModel | None):
        """Overrides stay overrides: a saved model re-parsed must mean what the file
        meant (dumping every default would make them all overrides, e.g. the
        controller's 2 s ramps over the site's fast hybrid ones)."""
        return None if settings is None else settings.model_dump(mode="json", exclude_unset=True)

    @field_validator("initial_stiffness")
    @classmethod
    def _six_by_six(cls, value):
        if value is not None and (len(value) != 6 or any(len(row) != 6 for row in value)):
            raise ValueError("initial_stiffness must be 6×6")
        return value


SubstructureModel = Annotated[Union[NumericalSubstructureModel, ExperimentalSubstructureModel],
                              Field(discriminator="kind")]


class ErrorBounds(_Strict):
    """Where a continuous run stops and holds: each error indicator's bound (None: not checked)."""

    tracking_error_m: float | None = Field(
        None, gt=0, description="the largest |measured − target| of a step on a translation at a box, m")
    load_error_ratio: float | None = Field(
        None, gt=0, description="|measured − held| / |held| on a load-controlled DOF at a box")
    energy_error_ratio: float | None = Field(
        None, gt=0, description="Mosqueda's energy error over the largest input energy so far")
    check_after_s: float = Field(
        1.0, ge=0, description="the energy error ratio is given and checked from this model time on (the "
                               "input energy is near zero at first, so any ratio is noise)")


class ContinuousModel(_Strict):
    """A continuous test (the box never stops between steps); absent: ramp-hold at every step."""

    time_scale: float = Field(10.0, ge=1.0, le=100.0, description="test time / model time (1: real time)")
    clock: Literal["virtual", "realtime"] = Field(
        "virtual", description="simulated sites' clock: as fast as the machine allows, or paced to the wall clock")
    trajectory: ContinuousSettings | None = Field(
        None, description="the fields of ContinuousSettings to change (time_scale is the one above)")
    bounds: ErrorBounds = ErrorBounds()

    def settings(self) -> ContinuousSettings:
        """The ``ContinuousSettings`` of every site: ``trajectory``'s fields, at ``time_scale``."""
        given = {} if self.trajectory is None else self.trajectory.model_dump(exclude_unset=True)
        return ContinuousSettings(**{**given, "time_scale": self.time_scale})


class HybridModel(_Strict):
    """A hybrid simulation: the structure, the integrator, the earthquake, the substructures."""

    name: str = Field(min_length=1, max_length=200)
    description: str = ""
    dofs: list[str] = Field(min_length=1, max_length=200, description="names of the global DOFs")
    mass: list[float] | Matrix = Field(description="n×n, or its diagonal, kg (kg·m² on rotations)")
    stiffness: Matrix | None = Field(None, description="the linear part's K, n×n, N/m; absent = zero")
    damping: Matrix | RayleighDamping | None = Field(
        None, description="C, n×n, N·s/m; or Rayleigh from two modal ratios; absent = none")
    integrator: IntegratorModel
    ground_motion: GroundMotionModel
    substructures: list[SubstructureModel] = Field(default_factory=list)
    continuous: ContinuousModel | None = Field(
        None, description="run as one continuous trajectory (hybrid.md); absent: ramp-hold at every step")

    @model_validator(mode="after")
    def _consistent(self):
        n = len(self.dofs)
        if len(set(self.dofs)) != n:
            raise ValueError("dofs: names must be unique")
        mass = self.mass_matrix()
        if mass.shape != (n, n):
            raise ValueError(f"mass must be {n} values (diagonal) or {n}×{n}, one per DOF")
        if np.any(np.diag(mass) <= 0) or not np.allclose(mass, mass.T):
            raise ValueError("mass must be symmetric with every diagonal term > 0")
        if self.stiffness is not None and _shape(self.stiffness) != (n, n):
            raise ValueError(f"stiffness must be {n}×{n}")
        if isinstance(self.damping, list) and _shape(self.damping) != (n, n):
            raise ValueError(f"damping must be {n}×{n}")
        if isinstance(self.damping, RayleighDamping) and self.damping.rayleigh.modes is not None:
            if max(self.damping.rayleigh.modes) > n:
                raise ValueError(f"rayleigh: the model has {n} modes")
        for i, component in enumerate(self.ground_motion.components):
            if len(component.direction) != n:
                raise ValueError(f"ground_motion.components[{i}].direction must have {n} values, one per DOF")
        self._check_records()
        names = [s.name for s in self.substructures]
        if len(set(names)) != len(names):
            raise ValueError("substructures: names must be unique")
        for sub in self.substructures:
            unknown = [d for d in sub.dofs if d not in self.dofs]
            if unknown:
                raise ValueError(f"substructure {sub.name!r}: unknown dofs {unknown} (model dofs: {self.dofs})")
        self._one_substructure_per_box()
        return self

    def _one_substructure_per_box(self) -> None:
        """Two substructures on one box of the station would send it each other's targets."""
        on_box: dict[str, str] = {}
        for sub in self.substructures:
            if isinstance(sub, ExperimentalSubstructureModel) and isinstance(sub.site, LocalSite):
                if sub.site.box in on_box:
                    raise ValueError(f"substructures {on_box[sub.site.box]!r} and {sub.name!r} both run on "
                                     f"box {sub.site.box}: one experimental substructure per box")
                on_box[sub.site.box] = sub.name

    def _check_records(self) -> None:
        steps = []
        for i, component in enumerate(self.ground_motion.components):
            try:
                record = component.record()
            except ground_motion.GroundMotionError as error:
                raise ValueError(f"ground_motion.components[{i}]: {error}") from None
            steps.append(ground_motion.record_steps(record, self.integrator.dt_s))
        if max(steps) < 1:
            raise ValueError("ground_motion: the records are shorter than one time step")
        if self.integrator.steps is not None and self.integrator.steps > max(steps):
            raise ValueError(f"integrator.steps: {self.integrator.steps} > the {max(steps)} "
                             f"steps of dt_s the records cover")

    def mass_matrix(self) -> np.ndarray:
        """M (kg), n×n."""
        mass = np.array(self.mass, dtype=float)
        return np.diag(mass) if mass.ndim == 1 else mass

    def stiffness_matrix(self) -> np.ndarray:
        """The linear part's K (N/m), n×n (zeros when absent)."""
        n = len(self.dofs)
        return np.zeros((n, n)) if self.stiffness is None else np.array(self.stiffness, dtype=float)

    def local_boxes(self) -> list[str]:
        """The station's boxes the model's local sites run on, in the model's order."""
        return [sub.site.box for sub in self.substructures
                if isinstance(sub, ExperimentalSubstructureModel) and isinstance(sub.site, LocalSite)]

    def dof_indices(self, names: list[str]) -> list[int]:
        """Indices into ``dofs`` of the global DOF ``names``."""
        return [self.dofs.index(name) for name in names]

    def total_steps(self) -> int:
        """``integrator.steps``, or the steps of dt_s the longest record covers."""
        if self.integrator.steps is not None:
            return self.integrator.steps
        return max(ground_motion.record_steps(c.record(), self.integrator.dt_s)
                   for c in self.ground_motion.components)


def _shape(matrix) -> tuple[int, ...]:
    rows = len(matrix)
    widths = {len(row) for row in matrix}
    return (rows, widths.pop()) if len(widths) == 1 else (rows, -1)


def load_model(path: Path) -> HybridModel:
    """Read and validate a ``.json`` or ``.toml`` model file.

    Raises
    ------
    ModelFileError
        The file cannot be read or parsed, or the model is invalid; the message
        names the file and each problem's location.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ModelFileError(f"{path}: cannot read: {error.strerror}") from error
    try:
        if path.suffix.lower() == ".toml":
            data = tomllib.loads(text)
        elif path.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            raise ModelFileError(f"{path}: a model file is .json or .toml")
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        raise ModelFileError(f"{path}: cannot parse: {error}") from error
    return parse_model(data, base_dir=path.resolve().parent, source=str(path))


def parse_model(data, base_dir: Path | None = None, source: str = "model") -> HybridModel:
    """Validate a model from its parsed dict; relative paths resolve against ``base_dir``."""
    try:
        return HybridModel.model_validate(data, context={"base_dir": base_dir})
    except ValidationError as error:
        raise ModelFileError(f"{source}: invalid hybrid model:\n{_describe(error)}") from None


def _describe(error: ValidationError) -> str:
    lines = []
    for item in error.errors():
        where = ".".join(str(p) for p in item["loc"]) or "(top level)"
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            message = "unknown key"
        lines.append(f"  {where}: {message}")
    return "\n".join(lines)

