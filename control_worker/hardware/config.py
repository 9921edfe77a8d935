"""The worker configuration's ``hardware`` section: what is behind the ``Daq``, chosen once.

A discriminated union on ``kind`` (DESIGN §2: one backend interface, the
choice made at start-up, nowhere else):

- ``simulated``: the simulated box (``control_worker.simulation``): preset,
  specimen, sensors, errors, hydraulics, and where the plant runs;
- ``driver``: a real DAQ behind an installed driver (the contract it fills is
  in ``docs/hardware.md``); this section is what the lab writes for it.

Only :mod:`control_worker.hardware.factory` turns this section into a ``Daq``.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from control_worker.geometry import PRESETS
from control_worker.simulation.config import SimulatedBoxConfig

Six = tuple[float, float, float, float, float, float]
Channel = Annotated[str, Field(min_length=1, max_length=64)]
Names = tuple[Channel, Channel, Channel, Channel, Channel, Channel]


class SimulatedHardware(SimulatedBoxConfig):
    """The simulated box (every field of :class:`SimulatedBoxConfig`) and where its plant runs.

    ``plant``: ``"process"`` in its own real-time process behind a plant link
    (the hydraulics outlive the controller), ``"inprocess"`` inside the worker
    (the virtual clock), ``"auto"`` the first with the real-time clock and the
    second with the virtual one. The worker's ``--plant`` overrides it.
    """

    kind: Literal["simulated"] = "simulated"
    plant: Literal["auto", "process", "inprocess"] = "auto"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class DriverChannels(_Strict):
    """The DAQ's channel names per actuator, in the order X1, X2, Y1, Z1, Z2, Z3,
    and the digital lines of the hydraulic supply (report §3.3.2)."""

    strokes: Names = Field(description="LVDT inputs")
    forces: Names = Field(description="load-cell inputs")
    commands: Names = Field(description="set-point outputs to the analog controllers")
    servo_errors: Names | None = Field(None, description="the analog controllers' error outputs; None: not wired")
    pressure_low: Channel = Field(description="digital output: low-pressure solenoid")
    pressure_high: Channel = Field(description="digital output: high-pressure solenoid")
    emergency_stop: Channel = Field(description="digital output: the e-stop relay (opens on a trip)")

    @field_validator("strokes", "forces", "commands", "servo_errors")
    @classmethod
    def _distinct(cls, names: Names | None) -> Names | None:
        if names is not None and len(set(names)) != 6:
            raise ValueError("six distinct channel names, one per actuator")
        return names


class DriverUnits(_Strict):
    """SI per raw unit of each channel (the driver converts; the controller sees SI only).

    SI value = gain·(raw − offset); a command is written as command_m/gain + offset.
    """

    raw_unit: str = Field("V", description="what the driver's raw values are (V, counts, ...)")
    stroke_m_per_unit: Six
    stroke_offset_units: Six = (0.0,) * 6
    force_n_per_unit: Six
    force_offset_units: Six = (0.0,) * 6
    command_m_per_unit: Six
    command_offset_units: Six = (0.0,) * 6

    @field_validator("stroke_m_per_unit", "force_n_per_unit", "command_m_per_unit")
    @classmethod
    def _nonzero(cls, gains: Six) -> Six:
        if any(g == 0 for g in gains):
            raise ValueError("a gain of zero makes the channel read nothing")
        return gains


class DriverHardware(_Strict):
    """A real box behind an installed driver (``docs/hardware.md``).

    ``driver`` names an entry point in the ``lbcb_om.daq_drivers`` group, so
    only an installed package can be loaded, never an arbitrary module.
    """

    kind: Literal["driver"]
    preset: str = Field(description="the box's geometry and ratings (control_worker.geometry.PRESETS)")
    driver: str = Field(pattern=r"^[a-z0-9][a-z0-9_.-]*$", max_length=64,
                        description="entry point name in the lbcb_om.daq_drivers group")
    options: dict[str, str | float | int | bool] = Field(
        default_factory=dict, description="the driver's own settings (device, address, ...)")
    channels: DriverChannels
    units: DriverUnits

    @field_validator("preset")
    @classmethod
    def _known_preset(cls, name: str) -> str:
        if name not in PRESETS:
            raise ValueError(f"unknown box preset {name!r}; one of {', '.join(sorted(PRESETS))}")
        return name


Hardware = Annotated[SimulatedHardware | DriverHardware, Field(discriminator="kind")]
