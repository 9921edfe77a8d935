"""The station: one to three boxes, each its own worker, placed around one specimen.

A station document names its boxes (each a complete worker configuration: preset,
hand, control point, limits, hardware), where each box's control point sits in
the station's frame (the specimen's, as the external instrument of §4.3 measures
it), the specimen when one specimen is attached to several boxes, and what a
box's e-stop, trip or fault does to the others.

Today's one-box worker configuration is read as a station of one box ``A``
(:meth:`StationConfig.of_one`), so nothing changes for a lab with one box.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from control_worker.worker.config import WorkerConfig

MAX_BOXES = 3
BOX_IDS = ("A", "B", "C")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Placement(_Strict):
    """A box's control-point frame in the station's frame.

    ``position_m``: the box's control point (its specimen attachment) in the
    station frame; ``rotation_rad``: the Euler angles (Ψ = Rz·Ry·Rx, the
    kinematics' convention) of the box's frame axes in the station frame. The
    identity placement is a box whose frame is the station's.
    """

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @field_validator("position_m")
    @classmethod
    def _in_a_lab(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(abs(v) > 50.0 for v in value):
            raise ValueError("a box's position in the station is within 50 m of its origin (metres, not mm)")
        return value

    @field_validator("rotation_rad")
    @classmethod
    def _radians(cls, value: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(abs(v) > 7.0 for v in value):
            raise ValueError("rotations are in radians (|angle| ≤ 2π)")
        return value


class StationBox(_Strict):
    """One box of the station: its id, its worker's configuration, its placement."""

    id: Literal["A", "B", "C"]
    worker: WorkerConfig = Field(default_factory=WorkerConfig)
    placement: Placement = Placement()


class StiffnessMatrixSpecimen(_Strict):
    """A linear elastic specimen over every box's six attachment DOFs.

    ``stiffness``: a symmetric 6N×6N matrix, rows and columns in box order then
    ``[x, y, z, rx, ry, rz]``, in the station frame at each box's attachment
    point (N/m, N/rad, N·m/m, N·m/rad); the loads the boxes apply are K·u.
    """

    kind: Literal["stiffness-matrix"]
    stiffness: list[list[float]]


class CantileverSpecimen(_Strict):
    """A column clamped at its base, one box at its top and one at ``mid_height``.

    Each segment is one of the simulated pier models (``segment`` kind and
    params, the segment's length its ``length_m``), the lower from the base to
    the middle box, the upper from there to the top box. ``top`` and ``middle``
    name the boxes.
    """

    kind: Literal["cantilever"]
    top: Literal["A", "B", "C"] = "A"
    middle: Literal["A", "B", "C"] = "B"
    segment: Literal["linear-beam-column", "rc-pier", "bolted-angle-column"] = "rc-pier"
    lower: dict[str, float] = Field(default_factory=dict, description="the lower segment's params")
    upper: dict[str, float] = Field(default_factory=dict, description="the upper segment's params")

    @model_validator(mode="after")
    def _two_boxes(self) -> CantileverSpecimen:
        if self.top == self.middle:
            raise ValueError("the cantilever's top and middle boxes are two different boxes")
        return self


class StationConfig(_Strict):
    """The station's one validated document."""

    name: str = Field("station", min_length=1, max_length=64)
    boxes: list[StationBox] = Field(default_factory=lambda: [StationBox(id="A")], min_length=1,
                                    max_length=MAX_BOXES)
    specimen: StiffnessMatrixSpecimen | CantileverSpecimen | None = Field(
        None, discriminator="kind",
        description="one specimen attached to several boxes; None: each box's own (its hardware's specimen)")
    hold_all: bool = Field(True, strict=True,
                           description="an e-stop, trip or fault on one box holds every box (one specimen)")

    @model_validator(mode="after")
    def _consistent(self) -> StationConfig:
        ids = [box.id for box in self.boxes]
        if len(set(ids)) != len(ids):
            raise ValueError(f"box ids are unique; got {', '.join(ids)}")
        if list(ids) != sorted(ids):
            raise ValueError(f"boxes are listed in id order (A, B, C); got {', '.join(ids)}")
        spec = self.specimen
        if spec is not None:
            if any(box.worker.hardware.kind != "simulated" for box in self.boxes):
                raise ValueError("a station specimen is simulated: every box's hardware is 'simulated'")
            if isinstance(spec, StiffnessMatrixSpecimen):
                n = 6 * len(self.boxes)
                if len(spec.stiffness) != n or any(len(row) != n for row in spec.stiffness):
                    raise ValueError(f"the stiffness matrix of {len(self.boxes)} box(es) is {n}×{n}")
                for i in range(n):
                    for j in range(i):
                        a, b = spec.stiffness[i][j], spec.stiffness[j][i]
                        if abs(a - b) > 1e-9 * max(abs(a), abs(b), 1.0):
                            raise ValueError(f"the stiffness matrix is symmetric (K[{i}][{j}] ≠ K[{j}][{i}])")
            else:
                missing = {spec.top, spec.middle} - set(ids)
                if missing:
                    raise ValueError(f"the cantilever names box(es) {', '.join(sorted(missing))}, "
                                     "not in the station")
        return self

    @property
    def ids(self) -> list[str]:
        return [box.id for box in self.boxes]

    def box(self, box_id: str) -> StationBox:
        for box in self.boxes:
            if box.id == box_id:
                return box
        raise KeyError(f"no box {box_id!r} in the station (boxes: {', '.join(self.ids)})")

    @property
    def coupled(self) -> bool:
        """One specimen attached to several boxes (the boxes' plants are one)."""
        return self.specimen is not None

    @classmethod
    def of_one(cls, worker: WorkerConfig) -> StationConfig:
        """Today's one-box configuration as a station of one box ``A``."""
        return cls(boxes=[StationBox(id="A", worker=worker)])

    @classmethod
    def read(cls, document: dict) -> StationConfig:
        """A station document, or a one-box worker configuration read as a station of one."""
        if "boxes" in document:
            return cls.model_validate(document)
        return cls.of_one(WorkerConfig.model_validate(document))

    @classmethod
    def load(cls, path: str | Path) -> StationConfig:
        return cls.read(json.loads(Path(path).read_text()))

    def with_box(self, box_id: str, worker: WorkerConfig) -> StationConfig:
        """This station with box ``box_id``'s worker configuration replaced."""
        boxes = [StationBox(id=b.id, worker=worker, placement=b.placement) if b.id == box_id else b
                 for b in self.boxes]
        self.box(box_id)
        return self.model_copy(update={"boxes": boxes})
