"""The parameters of the worker's commands: validated before anything acts."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from control_worker.calibration.full import FullCalibrationSettings
from control_worker.calibration.plan import VerificationSettings
from control_worker.control.continuous import ContinuousSettings
from control_worker.control.mixed_mode import parse_modes
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.geometry import ACTUATOR_NAMES
from control_worker.hardware.daq import Pressure
from control_worker.kinematics import as_pose


class Params(BaseModel):
    model_config = {"extra": "forbid", "allow_inf_nan": False}


class PressureRequest(Params):
    state: Pressure


class Jog(Params):
    actuator: str
    delta_m: float
    settings: RampHoldSettings | None = None

    def model_post_init(self, _) -> None:
        if self.actuator not in ACTUATOR_NAMES:
            raise ValueError(f"unknown actuator {self.actuator!r}; use {', '.join(ACTUATOR_NAMES)}")


#: A station tick to start on: a whole number (not a float, not a bool), none by default.
StartTick = Field(None, strict=True, ge=0, description="the station tick the ramp starts on")
#: The station step a box's step belongs to (the backend's number), carried into its record.
StationStep = Field(None, strict=True, ge=1, description="the station step this step is part of")


class Move(Params):
    pose: list[float]
    settings: RampHoldSettings | None = None
    start_tick: int | None = StartTick
    station_step: int | None = StationStep


class Step(Params):
    target: list[float]
    load_axes: frozenset[str] = frozenset()
    settings: RampHoldSettings | None = None
    start_tick: int | None = StartTick
    station_step: int | None = StationStep

    def model_post_init(self, _) -> None:
        parse_modes(set(self.load_axes))


class PlaylistItem(Params):
    target: list[float]
    load_axes: frozenset[str] = frozenset()


MAX_PLAYLIST_BYTES = 1 << 20
MAX_PLAYLIST_ITEMS = 10_000
_PLAYLIST_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}")


class ContinuousPlaylist(Params):
    """A playlist run as one continuous path (``control/continuous.py``): a row reached every
    ``interval_s`` seconds, the box never stopping between rows."""

    interval_s: float = Field(ge=0.005, le=600.0, description="time from one row to the next, s")
    trajectory: ContinuousSettings | None = Field(
        None, description="the fields of ContinuousSettings to change (time_scale does not apply)")

    def settings(self) -> ContinuousSettings:
        given = {} if self.trajectory is None else self.trajectory.model_dump(exclude_unset=True)
        return ContinuousSettings(**given)


class ContinuousStart(Params):
    """A continuous path whose targets come one by one (``continuous_target``): a hybrid run's
    coordinator posts each step's target; a target every ``interval_s`` at full speed."""

    load_axes: frozenset[str] = frozenset()
    interval_s: float = Field(ge=0.005, le=600.0, description="time from one target to the next, s")
    trajectory: ContinuousSettings | None = Field(
        None, description="the fields of ContinuousSettings to change (time_scale does not apply)")

    def model_post_init(self, _) -> None:
        parse_modes(set(self.load_axes))

    def settings(self) -> ContinuousSettings:
        given = {} if self.trajectory is None else self.trajectory.model_dump(exclude_unset=True)
        return ContinuousSettings(**given)


class ContinuousTarget(Params):
    target: list[float] = Field(min_length=6, max_length=6)


class ContinuousSamples(Params):
    after: int = Field(0, ge=0, description="samples with a larger index than this")


class Playlist(Params):
    targets: list[PlaylistItem] | None = Field(None, max_length=MAX_PLAYLIST_ITEMS)
    file: str | None = Field(None, max_length=200)
    continuous: ContinuousPlaylist | None = None

    def items(self, playlist_dir: Path) -> list[tuple[np.ndarray, frozenset[str]]]:
        """The targets, given inline or read from ``file``: a plain name of a JSON
        list in ``playlist_dir`` (no other path: a command must not make the
        worker read whatever file it names), at most ``MAX_PLAYLIST_BYTES``."""
        if (self.targets is None) == (self.file is None):
            raise ValueError("give either 'targets' or 'file'")
        entries = self.targets
        if self.file is not None:
            if not _PLAYLIST_NAME.fullmatch(self.file):
                raise ValueError(f"a playlist file is a plain name (letters, digits, '.', '_', '-') "
                                 f"of a file in {playlist_dir}, not {self.file[:100]!r}")
            path = playlist_dir / self.file
            try:
                if path.stat().st_size > MAX_PLAYLIST_BYTES:
                    raise ValueError(f"playlist {self.file} is larger than {MAX_PLAYLIST_BYTES} bytes")
                raw = json.loads(path.read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"cannot read playlist {self.file}: {exc}") from None
            if not isinstance(raw, list) or len(raw) > MAX_PLAYLIST_ITEMS:
                raise ValueError(f"playlist {self.file} must be a JSON list of at most "
                                 f"{MAX_PLAYLIST_ITEMS} targets")
            entries = [PlaylistItem.model_validate(e if isinstance(e, dict) else {"target": e})
                       for e in raw]
        if not entries:
            raise ValueError("the playlist is empty")
        out = []
        for k, entry in enumerate(entries):
            parse_modes(set(entry.load_axes))
            out.append((as_pose(entry.target, f"playlist item {k}"), entry.load_axes))
        return out


class Calibrate(Params):
    method: Literal["lengths", "full"] = "lengths"
    instrument: Literal["simulated", "import"] = "simulated"
    paths_m: list[tuple[float, float, float, float, float, float]] | None = Field(
        None, max_length=24, description="lengths: stroke paths; None: Table 4.1")
    samples: int = Field(200, ge=2, le=10_000, description="external readings averaged per stop")
    max_iterations: int = Field(3, ge=1, le=10, description="lengths: iterations of Eqs. 4.25-4.28")
    poses: int = Field(FullCalibrationSettings().poses, ge=9, le=200, description="full: identification poses")
    seed: int = Field(0, ge=0, description="full: seed of the candidate poses")
    # Within the presets' tight bands (±25.4 mm, ±5° on the 1/5th box) the actuators swing
    # less than on the CLI's free box: each initial length and its base pin's coordinate
    # along the actuator are told apart less well, and the scaled Jacobian's condition
    # number is 7-10·10³ whatever the number of poses (24-48), with the held-out errors
    # still ~0.01 % of full stroke. The worker's default allows that, not more.
    max_condition: float = Field(3e4, gt=1, le=1e6, description="full: of the gauge-fixed scaled Jacobian")
    step: RampHoldSettings | None = None
    verification: VerificationSettings | None = VerificationSettings()


class Import(Params):
    csv: str = Field(max_length=60_000, description="stop,x_m,y_m,z_m,rx_rad,ry_rad,rz_rad rows")


class Ack(Params):
    up_to: int


#: One line of printable text: what a cancel's ``by`` and ``reason`` may hold (they go to the log).
_ONE_LINE = r"^[^\x00-\x1f\x7f]*$"


class Cancel(Params):
    """Who ends the motion and why, for the log and the ``abort`` event: ``"cancelled by
    <by>[: <reason>]"``."""

    by: str = Field("the operator", min_length=1, max_length=160, pattern=_ONE_LINE)
    reason: str | None = Field(None, min_length=1, max_length=256, pattern=_ONE_LINE)

    def describe(self) -> str:
        return f"cancelled by {self.by}" + ("" if self.reason is None else f": {self.reason}")

