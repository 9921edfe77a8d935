"""The simulated LBCB: actuators, true geometry, specimen, transducers (DESIGN §5).

Each tick the analog loops drive the pistons against the reaction forces of
the last tick; the true platform pose follows from the true lengths by forward
kinematics on the *true* geometry (nominal pins, or those of ``errors``, and
initial lengths off by ``initial_length_errors_m``; the pistons move the LVDT
reading / (1 + g), see ``simulation/errors.py``); the specimen answers that pose, relative to
the pose it was attached at, with loads; the actuator forces that carry those
loads follow by statics, and are what the pistons push against in the next
tick's hydraulics (``simulation/hydraulics.py``: DAC, valve, oil column, the
pistons' and the platform's mass, whose coupling matrices are refreshed at
attachment and every ``DYNAMICS_REFRESH_TICKS``). The load cells read the rod
forces, inertia and seal friction included.

The specimen's zero is where it was bolted on: :meth:`SimulatedBox.attach_specimen`
records an :class:`AttachEvent` (time and true pose) and from then on the
specimen sees ``pose − attach pose`` (small rotations, as in its model). By
default it is attached at construction, at the true rest pose (the power-up
strokes on the true geometry), so a box with length errors or a skewed rest
starts unloaded and an error-free box at zero stroke is zeroed at the origin,
as before; ``specimen.attached = false`` leaves it off (no loads) until attached.
With ``specimen.damper`` the specimen is wrapped in a
:class:`~control_worker.simulation.specimens.ParallelDamper`: each tick it adds
the damper force of the platform's velocity over the tick, explicitly (the
hydraulics' substeps see it as part of the reaction forces of the tick's start,
not in their stiffness: it is no stiffness).

A station's plant (``simulation/station_plant.py``) loads several boxes with
one specimen: it couples each box (:meth:`SimulatedBox.couple`: the loads come
from outside, the hydraulics take the coupled specimen's block at this box as
the specimen's stiffness) and runs every tick in two phases,
:meth:`SimulatedBox.advance_motion` (actuators and pose) on every box, then
:meth:`SimulatedBox.apply_loads` with what the specimen answers to every box's
:meth:`SimulatedBox.relative_pose`; its motion phase is
:meth:`SimulatedBox.advance_actuators` several times a tick, the boxes in
lockstep, then :meth:`SimulatedBox.follow_actuators`.
:meth:`SimulatedBox.advance` is the two phases with the box's own specimen.

For fault-injection tests a transducer can be made to read NaN, +Inf or to
freeze at its present reading (:meth:`SimulatedBox.inject_sensor_fault`), and
an actuator can stall: its piston stops whatever its valve asks
(:meth:`SimulatedBox.stall_actuator`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control_worker.geometry import preset
from control_worker.kinematics import Kinematics
from control_worker.hardware.daq import Pressure
from control_worker.simulation.actuators import ActuatorBank
from control_worker.simulation.config import (DAMPER_MAX_TICK_S, STABLE_DAMPING, SimulatedBoxConfig,
                                              SpecimenModel)
from control_worker.simulation.errors import draw_errors
from control_worker.simulation.hydraulics import reflected
from control_worker.simulation.sensors import Channels, ExternalPoseSensor
from control_worker.simulation.specimens import ParallelDamper, make_specimen

SENSOR_FAULT_KINDS = ("none", "nan", "inf", "frozen")
# The mass and stiffness seen by the actuators change little with the pose.
DYNAMICS_REFRESH_TICKS = 1000


def _build_specimen(model: SpecimenModel):
    """The specimen of ``model``, wrapped in its damper if it has one."""
    specimen = make_specimen(model.kind, **model.params)
    if model.damper is None:
        return specimen
    return ParallelDamper(specimen, model.damper.damping, model.damper.exponent, STABLE_DAMPING)


@dataclass(frozen=True)
class AttachEvent:
    """The specimen bolted to the platform.

    Attributes
    ----------
    time_s : float
        Plant time of the attachment (s).
    pose : tuple of float
        True control-point pose then, ``[x, y, z, rx, ry, rz]`` (m, rad): the
        specimen's zero.
    """

    time_s: float
    pose: tuple[float, ...]

    def to_dict(self) -> dict:
        """The event as stored with a run (SI units)."""
        return {"event": "attach", "time_s": self.time_s, "pose": list(self.pose)}


class SimulatedBox:
    """A physically modelled 6-actuator box with its specimen.

    Parameters
    ----------
    config : SimulatedBoxConfig, optional
        Box, hydraulics, sensors and specimen; defaults to the 1/5th-scale box
        with the RC pier.
    plant_kinematics : callable, optional
        ``plant_kinematics(true_geometry, control_point_m=...)`` builds the
        solver the platform follows its true lengths with (``forward``,
        ``follow``, ``follow_forces``, ``loads_to_actuators``, ``jacobian`` as
        :class:`Kinematics` has them); defaults to :class:`Kinematics`. A test
        gives an independent one, so that the plant does not share the
        controller's kinematics.
    time_s : float
        The plant time at power-up (s): 0, or a station plant's station time.
    """

    def __init__(self, config: SimulatedBoxConfig | None = None, plant_kinematics=Kinematics,
                 time_s: float = 0.0):
        self.config = config or SimulatedBoxConfig()
        cfg = self.config
        self.nominal_geometry = preset(cfg.preset)
        # Unmodelled errors (simulation/errors.py): pins, LVDT gains, instrument frame and bias.
        self.errors = draw_errors(cfg.errors, cfg.sensors, self.nominal_geometry)
        self.true_geometry = self.errors.true_geometry(self.nominal_geometry, cfg.initial_length_errors_m)
        # The actuators' strokes are what their LVDTs read (the analog loops close on
        # them); the piston moves reading / (1 + g).
        self._piston_per_reading = (1.0 / (1.0 + self.errors.lvdt_gains)).tolist()
        self._plant = plant_kinematics(self.true_geometry, control_point_m=cfg.attachment_point_m)
        self.specimen = _build_specimen(cfg.specimen)
        self._damped = cfg.specimen.damper is not None and any(cfg.specimen.damper.damping)
        self.actuators = ActuatorBank(cfg.actuators, self.nominal_geometry.force_capacity_n,
                                      self.nominal_geometry.stroke_limit_m, cfg.initial_strokes_m,
                                      self.errors.lvdt_gains)
        rng = np.random.default_rng(cfg.seed)
        sensors = cfg.sensors
        self._lvdt = Channels(self.nominal_geometry.stroke_limit_m, sensors.lvdt_noise_m,
                              sensors.adc_bits, rng)
        self._load_cells = Channels(self.nominal_geometry.force_capacity_n * sensors.load_cell_range_factor,
                                    sensors.load_cell_noise_n, sensors.adc_bits, rng)
        self._servo_error = Channels(self.nominal_geometry.stroke_limit_m * 2, sensors.lvdt_noise_m,
                                     sensors.adc_bits, rng)
        self._external = ExternalPoseSensor(sensors, rng, self.errors)
        self.time_s = float(time_s)
        self.pose = self._plant.forward(self.actuators.piston_strokes, guess=np.zeros(6))
        self.loads = np.zeros(6)
        self.forces = [0.0] * 6
        self.attach_events: list[AttachEvent] = []
        self._attach_pose: np.ndarray | None = None
        self._coupled_stiffness: np.ndarray | None = None
        self._ticks_since_refresh = 0
        self._refresh_dynamics()
        if cfg.specimen.attached:
            self.attach_specimen()
        self._sensor_fault, self._fault_channel = "none", 0
        self._frozen_value: float | None = None
        self._stalled: int | None = None

    # ---- the specimen -----------------------------------------------------------------
    @property
    def specimen_attached(self) -> bool:
        return self._attach_pose is not None

    def attach_specimen(self) -> AttachEvent:
        """Bolt the specimen on at the platform's present true pose, its zero
        from now on; it carries no load until the platform moves.

        Returns
        -------
        AttachEvent
            Also appended to :attr:`attach_events`.

        Raises
        ------
        RuntimeError
            If it is already attached (nothing changes).
        """
        if self._attach_pose is not None:
            raise RuntimeError(f"the specimen is already attached (at t = "
                               f"{self.attach_events[-1].time_s:.3f} s)")
        self._attach_pose = self.pose.copy()
        event = AttachEvent(self.time_s, tuple(float(v) for v in self.pose))
        self.attach_events.append(event)
        if self._coupled_stiffness is None:
            # A coupled box's loads come with its station's next loads phase.
            self.loads = self.specimen.respond(self.pose - self._attach_pose)
            self.forces = self._plant.loads_to_actuators(self.loads, self.pose)
        self._refresh_dynamics()
        return event

    def relative_pose(self) -> np.ndarray | None:
        """The true pose minus the attach pose (the specimen's motion, small
        rotations), or None while the specimen is detached."""
        return None if self._attach_pose is None else self.pose - self._attach_pose

    @property
    def coupled(self) -> bool:
        """The box's loads come from a specimen outside it (:meth:`couple`)."""
        return self._coupled_stiffness is not None

    def couple(self, stiffness) -> None:
        """Load the box from a specimen outside it (a station's) from now on.

        Its own specimen is no longer asked: each tick is :meth:`advance_motion`
        then :meth:`apply_loads`. The box carries nothing until the first loads.

        Parameters
        ----------
        stiffness : array_like, shape (6, 6)
            The outside specimen's elastic stiffness at this box's attachment, in
            the box's frame (its diagonal block): what the hydraulics' substeps
            take as the specimen's stiffness (``hydraulics.reflected``).

        Raises
        ------
        ValueError
            ``stiffness`` is not a finite 6×6 matrix (nothing changes).
        """
        stiffness = np.array(stiffness, dtype=float)
        if stiffness.shape != (6, 6) or not np.isfinite(stiffness).all():
            raise ValueError(f"a coupled box's stiffness is a finite 6×6 matrix, got shape {stiffness.shape}")
        self._coupled_stiffness = stiffness
        self.loads = np.zeros(6)
        self.forces = self._plant.loads_to_actuators(self.loads, self.pose)
        self._refresh_dynamics()

    def _refresh_dynamics(self) -> None:
        """The actuators' coupling matrices at the present pose (``hydraulics.reflected``)."""
        if self._attach_pose is None:
            stiffness = np.zeros((6, 6))
        elif self._coupled_stiffness is not None:
            stiffness = self._coupled_stiffness
        else:
            stiffness = self.specimen.elastic_stiffness()
        platform = self.config.platform
        self.actuators.set_dynamics(*reflected(
            self._plant, self.pose, stiffness, self.config.actuators.piston_mass_kg,
            platform.mass_kg, platform.inertia_kg_m2))
        self._ticks_since_refresh = 0

    # ---- fault injection -------------------------------------------------------------
    def inject_sensor_fault(self, kind: str, channel: int = 0) -> None:
        """Make one transducer fail: ``kind`` "nan", "inf" (+Inf) or "frozen" (it
        keeps its present reading); "none" repairs it.

        Parameters
        ----------
        kind : {"none", "nan", "inf", "frozen"}
        channel : int
            0-5 the LVDTs of X1..Z3, 6-11 their load cells.
        """
        if kind not in SENSOR_FAULT_KINDS:
            raise ValueError(f"unknown sensor fault {kind!r}; use {', '.join(SENSOR_FAULT_KINDS)}")
        if not 0 <= channel < 12:
            raise ValueError(f"sensor channel {channel} is not 0-11 (LVDTs 0-5, load cells 6-11)")
        self._sensor_fault, self._fault_channel, self._frozen_value = kind, int(channel), None

    def stall_actuator(self, actuator: int | None) -> None:
        """Stop actuator ``actuator`` (0-5) where it is, e.g. a seized piston; None frees it."""
        if actuator is not None and not 0 <= actuator < 6:
            raise ValueError(f"actuator {actuator} is not 0-5")
        self._stalled = actuator

    def _with_fault(self, readings: list[float], first: int) -> list[float]:
        """``readings`` of channels first..first+5 with the injected fault applied."""
        j = self._fault_channel - first
        if self._sensor_fault == "none" or not 0 <= j < 6:
            return readings
        if self._sensor_fault == "frozen":
            if self._frozen_value is None:
                self._frozen_value = readings[j]
            readings[j] = self._frozen_value
        else:
            readings[j] = float("nan") if self._sensor_fault == "nan" else float("inf")
        return readings

    # ---- plant -------------------------------------------------------------------
    def advance(self, dt_s: float) -> None:
        """Integrate the plant over one tick of ``dt_s`` seconds, loaded by its own specimen.

        Raises
        ------
        RuntimeError
            The box is coupled: its station's plant runs the two phases.
        ValueError
            A damped specimen and a tick longer than ``DAMPER_MAX_TICK_S``, where
            the explicit damper is unstable (nothing changes).
        """
        if self._coupled_stiffness is not None:
            raise RuntimeError("a coupled box is advanced by its station: advance_motion, then apply_loads")
        if self._damped and dt_s > DAMPER_MAX_TICK_S * (1 + 1e-9):
            raise ValueError(f"a damped specimen needs plant ticks of at most {DAMPER_MAX_TICK_S * 1e3:g} ms "
                             f"(its damping bounds hold at 1 kHz and faster), not {dt_s * 1e3:.4g} ms")
        self.advance_motion(dt_s)
        relative = self.relative_pose()
        if relative is None:
            self.apply_loads(None)
            return
        # A rate-dependent specimen (a damper in parallel) takes the tick's duration.
        respond_over = getattr(self.specimen, "respond_over", None)
        self.apply_loads(self.specimen.respond(relative) if respond_over is None
                         else respond_over(relative, dt_s))

    def advance_motion(self, dt_s: float) -> None:
        """The tick's first phase: the actuators over ``dt_s`` seconds against
        the last tick's reaction forces, and the platform pose they give."""
        self.advance_actuators(dt_s, self.forces)
        self.follow_actuators(dt_s)

    def advance_actuators(self, dt_s: float, forces) -> None:
        """The actuators over ``dt_s`` seconds against the reaction ``forces`` (N,
        six) predicted for now: :meth:`advance_motion`'s first half, which a
        station's plant calls several times a tick to integrate its coupled
        boxes in lockstep, each with the others' piston motion."""
        self.actuators.advance(dt_s, forces, self._stalled)

    def follow_actuators(self, dt_s: float) -> None:
        """The platform pose the actuators' true lengths give, ending the motion
        phase of a tick of ``dt_s`` seconds."""
        # With the pressure off too: the valves are closed, but the oil gives.
        self.pose = np.array(self._plant.follow(self.actuators.piston_strokes))
        self.time_s += dt_s

    def actuator_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """(G, J⁻¹) at the present true pose: the actuator forces f = G·L that
        carry loads L, and the motion Δu = J⁻¹·Δl of piston motions Δl (Eq. A.4);
        a Cartesian stiffness K appears to the actuators as G·K·J⁻¹
        (``hydraulics.reflected``)."""
        g = np.column_stack([self._plant.loads_to_actuators(e, self.pose) for e in np.eye(6)])
        return g, np.linalg.inv(self._plant.jacobian(self.pose))

    def apply_loads(self, loads) -> None:
        """The tick's second phase: the specimen's loads at this tick's pose,
        the actuator forces that carry them by statics, the dynamics refreshed
        every ``DYNAMICS_REFRESH_TICKS`` ticks.

        Parameters
        ----------
        loads : ndarray, shape (6,), or None
            The loads on the specimen at the control point, in the box's frame
            (its answer to :meth:`relative_pose`); None while detached.

        Raises
        ------
        RuntimeError
            Loads for a detached box, or None for an attached one (nothing changes).
        """
        if (loads is None) != (self._attach_pose is None):
            raise RuntimeError("loads are applied to an attached specimen, and only to one")
        if loads is not None:
            self.loads = loads
            self.forces = self._plant.follow_forces(loads)
        self._ticks_since_refresh += 1
        if self._ticks_since_refresh >= DYNAMICS_REFRESH_TICKS:
            self._refresh_dynamics()

    def piston_strokes(self, readings) -> list[float]:
        """True piston strokes (m) of LVDT ``readings`` (m): reading / (1 + g_j)."""
        return [r * k for r, k in zip(readings, self._piston_per_reading)]

    # ---- the DAQ's view -------------------------------------------------------------
    def command(self, strokes_m) -> None:
        """Set the analog controllers' stroke set-points (m)."""
        self.actuators.commands = [float(c) for c in strokes_m]

    def set_pressure(self, state: Pressure | str) -> None:
        self.actuators.set_pressure(Pressure(state))

    @property
    def pressure(self) -> Pressure:
        return self.actuators.pressure

    def read_strokes(self) -> list[float]:
        """LVDT readings (m)."""
        return self._with_fault(self._lvdt.read(self.actuators.strokes), 0)

    def read_forces(self) -> list[float]:
        """Load-cell readings of the rod forces (N, + pushing the platform)."""
        forces = self.actuators.rod_forces()
        if self._stalled is not None:
            # A seized piston carries what the platform's statics ask, not its oil's push.
            forces[self._stalled] = self.forces[self._stalled]
        return self._with_fault(self._load_cells.read(forces), 6)

    def read_servo_errors(self) -> list[float]:
        """Command − stroke as the analog controllers see it (m), with LVDT noise."""
        a = self.actuators
        return self._servo_error.read([c - s for c, s in zip(a.commands, a.strokes)])

    def measure_pose_externally(self) -> np.ndarray:
        """External (Krypton-like) measurement of the true control-point pose."""
        return self._external.read(self.pose)
