"""The one place a ``Daq`` is built from the configuration's ``hardware`` section.

The worker (``control_worker.worker.service``, ``python -m control_worker``)
asks only this module for its DAQ; nothing else in the controller knows
whether the box is simulated. A ``simulated`` section gives the simulated box
in this process (:class:`SimulatedDaq`) or behind a plant link to its own
real-time process (:class:`PlantDaq`, started here when none runs); a
``driver`` section loads the installed driver named by ``driver`` from the
``lbcb_om.daq_drivers`` entry points (the contract: ``docs/hardware.md``).
"""

from __future__ import annotations

from importlib.metadata import entry_points
from typing import Literal

from control_worker.hardware.config import DriverHardware, SimulatedHardware
from control_worker.hardware.daq import Daq

DRIVER_GROUP = "lbcb_om.daq_drivers"

Placement = Literal["process", "inprocess"]


class DriverError(RuntimeError):
    """A driver's DAQ cannot be built."""


class NoDriverInstalled(DriverError):
    """The configuration names a driver no installed package provides."""


def plant_placement(hardware: SimulatedHardware, clock: str, override: str | None = None) -> Placement:
    """Where the simulated plant runs: ``override`` (the worker's ``--plant``),
    else ``hardware.plant``; ``"auto"`` is its own process with the real-time
    clock and this one with the virtual clock.

    Raises
    ------
    ValueError
        A plant process with the virtual clock (the plant runs in real time).
    """
    placement = override or hardware.plant
    if placement == "auto":
        placement = "process" if clock == "realtime" else "inprocess"
    if placement == "process" and clock == "virtual":
        raise ValueError("a plant process runs in real time; use --plant inprocess with the virtual clock")
    return placement


def build_daq(hardware: SimulatedHardware | DriverHardware, rate_hz: float, *, clock: str = "virtual",
              plant: str | None = None, link: str | None = None, config_path: str | None = None) -> Daq:
    """The DAQ behind ``hardware`` at ``rate_hz`` samples per second.

    Parameters
    ----------
    hardware : SimulatedHardware or DriverHardware
        The configuration's ``hardware`` section.
    rate_hz : float
        Sample and control rate, Hz.
    clock : {"virtual", "realtime"}
        The worker's clock (where an ``auto`` plant runs, :func:`plant_placement`).
    plant : {"process", "inprocess"}, optional
        Simulated hardware only, overriding ``hardware.plant``. In its own
        process the plant is behind the plant link ``link``: attached to if one
        runs, otherwise started with the configuration file ``config_path``
        (whose ``hardware`` it simulates).
    link, config_path : str, optional
        See ``plant``.

    Raises
    ------
    ValueError
        ``plant`` given for a driver, or a plant process with the virtual clock.
    NoDriverInstalled
        A ``driver`` section whose driver no installed package provides.
    DriverError
        The driver's DAQ lacks part of the ``Daq`` interface.
    """
    if isinstance(hardware, DriverHardware):
        if plant is not None:
            raise ValueError(f"--plant {plant}: a plant is simulated hardware, and this configuration's "
                             f"hardware is the driver {hardware.driver!r}")
        return _driver_daq(hardware, rate_hz)
    if plant_placement(hardware, clock, plant) == "process":
        if link is None:
            raise ValueError("a simulated plant in its own process needs the name of its plant link")
        return _plant_daq(link, config_path, rate_hz)
    from control_worker.hardware.simulated import SimulatedDaq
    from control_worker.simulation.box import SimulatedBox
    return SimulatedDaq(SimulatedBox(hardware), rate_hz)


def _plant_daq(link: str, config_path: str | None, rate_hz: float) -> Daq:
    """Attach to the plant process behind ``link``, starting one if none runs."""
    from control_worker.hardware.plant_link import PlantDaq, PlantLinkError
    from control_worker.simulation.plant_process import spawn

    try:
        return PlantDaq(link, rate_hz)
    except PlantLinkError:
        spawn(link, config_path, rate_hz)
        return PlantDaq(link, rate_hz)


def _driver_daq(hardware: DriverHardware, rate_hz: float) -> Daq:
    """The installed driver's ``open_daq(hardware, rate_hz)``, checked against the ``Daq`` interface."""
    found = entry_points(group=DRIVER_GROUP, name=hardware.driver)
    if not found:
        installed = sorted(entry.name for entry in entry_points(group=DRIVER_GROUP))
        raise NoDriverInstalled(
            f"no driver installed for hardware driver {hardware.driver!r}: no package provides it in the "
            f"{DRIVER_GROUP} entry points (installed: {', '.join(installed) or 'none'}; see docs/hardware.md)")
    open_daq = next(iter(found)).load()
    daq = open_daq(hardware, rate_hz)
    if not isinstance(daq, Daq):
        raise DriverError(f"driver {hardware.driver!r} returned {type(daq).__name__}, which lacks part "
                                "of the Daq interface (docs/hardware.md)")
    return daq
