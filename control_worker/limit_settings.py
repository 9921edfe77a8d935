"""The limits of one box as a validated settings document.

:class:`LimitSettings` is what a worker configuration carries (``limits``) and
what the backend stores and an admin edits; :meth:`LimitSettings.build` turns
it into the :class:`~control_worker.limits.Limits` the controller checks every
tick. :meth:`LimitSettings.for_preset` gives the defaults of each box preset:
tight, so that a new user's first mistake trips a limit before it loads the
specimen (each default is justified where it is set).

Every value is SI: strokes and Cartesian displacements in m, rotations in rad,
forces in N, moments in N·m, times in s. A band has six lower and six upper
bounds (actuators ``X1, X2, Y1, Z1, Z2, Z3``; Cartesian DOFs ``x, y, z, rx, ry,
rz``; loads ``Fx, Fy, Fz, Mx, My, Mz``) and the action of a trip.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from control_worker.geometry import ACTUATOR_NAMES, Geometry, preset
from control_worker.kinematics import Kinematics
from control_worker.limits import RATED_SPEED_M_S, Band, LimitAction, Limits

Six = tuple[float, float, float, float, float, float]

# The preset defaults as fractions of the box's ratings (justified in for_preset).
STROKE_FRACTION = 0.95          # of each actuator's half stroke
FORCE_FRACTION = 0.90           # of each actuator's rated force
TRANSLATION_FRACTION = 0.5      # Cartesian x, y, z band: of the X actuators' half stroke
INCREMENT_FRACTION = 0.2        # step increment (Cartesian and stroke): of the X half stroke
FOLLOWING_FRACTION = 0.04       # following error: at most this of the X half stroke ...
FOLLOWING_LAG_S = 0.016         # ... and at most the rated speed times this
ROTATION_RAD = math.radians(5.0)
ROTATION_INCREMENT_RAD = math.radians(2.0)
FOLLOWING_TIME_S = 0.5
FROZEN_CHANNEL_S = 1.0


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class BandSettings(_Strict):
    """Six lower and six upper bounds and what a trip does."""

    lower: Six
    upper: Six
    action: LimitAction = LimitAction.HOLD

    @model_validator(mode="after")
    def _ordered(self) -> BandSettings:
        if bad := [j for j in range(6) if not self.lower[j] < self.upper[j]]:
            raise ValueError(f"lower must be below upper on every channel (not on channel {bad[0]})")
        return self

    @classmethod
    def symmetric(cls, half, action: LimitAction = LimitAction.HOLD) -> BandSettings:
        half = [float(v) for v in half]
        return cls(lower=tuple(-v for v in half), upper=tuple(half), action=action)

    def band(self) -> Band:
        return Band(np.array(self.lower), np.array(self.upper), self.action)


class LimitSettings(_Strict):
    """Every limit of one box, each with its action (SI units).

    Parameters
    ----------
    stroke : BandSettings
        Actuator strokes, m.
    force : BandSettings
        Actuator forces, N (+ pushing the platform).
    displacement : BandSettings
        Cartesian pose at the control point: x, y, z in m, rx, ry, rz in rad.
    load : BandSettings
        Cartesian loads at the control point: Fx, Fy, Fz in N, Mx, My, Mz in N·m.
    increment_cartesian : six floats > 0
        Largest change of the Cartesian target from one step to the next (m, rad).
    increment_stroke : six floats > 0
        Largest change of the stroke targets from one step to the next (m).
    increment_action : LimitAction
    following_error_m : float > 0
        |command − measured stroke| allowed on any actuator ...
    following_error_time_s : float > 0
        ... for at most this long, s; then ``following_error_action``.
    following_error_action : LimitAction
    frozen_channel_s : float >= 0
        A stroke or force reading bit-identical for longer than this is a dead
        channel, s; 0 turns the check off (only for noiseless simulations).
    sensor_action : LimitAction
        Action of a reading that is not a number, a frozen channel or a pose
        the kinematics cannot find; never ``indicate``.
    """

    stroke: BandSettings
    force: BandSettings
    displacement: BandSettings
    load: BandSettings
    increment_cartesian: Six
    increment_stroke: Six
    increment_action: LimitAction = LimitAction.HOLD
    following_error_m: float = Field(gt=0)
    following_error_time_s: float = Field(gt=0)
    following_error_action: LimitAction = LimitAction.HOLD
    frozen_channel_s: float = Field(FROZEN_CHANNEL_S, ge=0)
    sensor_action: LimitAction = LimitAction.HOLD

    @model_validator(mode="after")
    def _consistent(self) -> LimitSettings:
        for name in ("increment_cartesian", "increment_stroke"):
            if any(v <= 0 for v in getattr(self, name)):
                raise ValueError(f"{name}: every increment must be positive")
        if self.sensor_action is LimitAction.INDICATE:
            raise ValueError("sensor_action cannot be indicate: without a valid reading there is no pose")
        return self

    @classmethod
    def for_preset(cls, name: str) -> LimitSettings:
        """The tight defaults of box preset ``name`` (``fifth-scale-left``, ...).

        - Strokes: ±95 % of each actuator's half stroke, so the controller holds
          a few mm before the piston reaches its end cushion (1/5th box: ±48.3 mm
          on X, ±24.1 mm on Y and Z).
        - Actuator forces: ±90 % of the rated force (1/5th box: ±4.0 kN), so a
          trip comes before the servo-valve saturates against the load.
        - Cartesian displacement: half the X actuators' half stroke and ±5°
          (1/5th box ±25.4 mm, full scale ±127 mm): the platform's travel in a
          quasi-static test rarely needs more, and a wrong unit (mm typed as m)
          trips before motion.
        - Cartesian loads: what 90 % of the actuator ratings can exert at zero
          pose, per DOF (Σ_j |∂F_i/∂f_j|·0.9·rating_j): never tighter than the
          actuator force limit, which binds first for any single actuator.
        - Increments: a fifth of the X half stroke and 2° per step, in Cartesian
          and in stroke targets (1/5th box 10.2 mm, full scale 50.8 mm): larger
          moves are made in several steps, each checked.
        - Following error: the rated speed × 16 ms, at most 4 % of the X half
          stroke, for 0.5 s (0.8 mm on both presets' 50 mm/s actuators). A valve
          is fully open at a servo error of rated speed / loop bandwidth (the
          simulated analog loop: 1.25 mm at Kp·v_max = 40 /s), so 0.8 mm held
          for half a second is a piston that does not follow: a stall at low
          pressure winds the command ~1.0 mm ahead of the pistons (and the old
          2.0 mm bound never tripped on it). It stays above what a working box
          shows: the P loop's residual at the actuators' force limit (~0.14 mm
          per kN, 0.56 mm at 4 kN) and the lag of the fastest ramp the
          increment limit allows (~0.8 mm at its peak, for a few ms).
        - A dead channel: a reading bit-identical for 1 s. LVDT and load-cell
          noise (σ 1.5 µm, 2 N, over ADC steps of 0.4 µm, 0.03 N) makes two
          readings in a row identical a few percent of the time at most, so
          1000 in a row never happen on a live channel; a plant process
          descheduled for a whole second is a fault worth a hold too.
        """
        geometry = preset(name)
        x_half_stroke = float(geometry.stroke_limit_m[0])
        translation, increment = TRANSLATION_FRACTION * x_half_stroke, INCREMENT_FRACTION * x_half_stroke
        return cls(
            stroke=BandSettings.symmetric(geometry.stroke_limit_m * STROKE_FRACTION),
            force=BandSettings.symmetric(geometry.force_capacity_n * FORCE_FRACTION),
            displacement=BandSettings.symmetric([translation] * 3 + [ROTATION_RAD] * 3),
            load=BandSettings.symmetric(_load_envelope(geometry, FORCE_FRACTION)),
            increment_cartesian=(increment,) * 3 + (ROTATION_INCREMENT_RAD,) * 3,
            increment_stroke=(increment,) * 6,
            following_error_m=min(FOLLOWING_FRACTION * x_half_stroke,
                                  FOLLOWING_LAG_S * RATED_SPEED_M_S.get(geometry.name, 0.05)),
            following_error_time_s=FOLLOWING_TIME_S,
        )

    def check_ratings(self, geometry: Geometry) -> None:
        """Refuse settings beyond what the box can do.

        Raises
        ------
        ValueError
            A stroke band beyond the actuators' stroke, a force band beyond
            their rated force, or a stroke increment beyond the full stroke.
        """
        strokes, forces = geometry.stroke_limit_m, geometry.force_capacity_n
        for label, band, rating, unit in (("stroke", self.stroke, strokes, "m"),
                                          ("force", self.force, forces, "N")):
            for j, name in enumerate(ACTUATOR_NAMES):
                if band.lower[j] < -rating[j] or band.upper[j] > rating[j]:
                    raise ValueError(f"limits.{label} on {name}: [{band.lower[j]:.6g}, {band.upper[j]:.6g}] {unit} "
                                     f"is beyond the actuator's rating ±{rating[j]:.6g} {unit} ({geometry.name})")
        for j, name in enumerate(ACTUATOR_NAMES):
            if self.increment_stroke[j] > 2.0 * strokes[j]:
                raise ValueError(f"limits.increment_stroke on {name}: {self.increment_stroke[j]:.6g} m "
                                 f"is beyond the full stroke {2.0 * strokes[j]:.6g} m")
        if self.following_error_m > 2.0 * float(np.max(strokes)):
            raise ValueError(f"limits.following_error_m: {self.following_error_m:.6g} m is beyond the "
                             "full stroke (the interlock could never trip)")

    def build(self, geometry: Geometry) -> Limits:
        """The :class:`Limits` of these settings for ``geometry`` (checked against its ratings)."""
        self.check_ratings(geometry)
        return Limits(stroke=self.stroke.band(), force=self.force.band(),
                      displacement=self.displacement.band(), load=self.load.band(),
                      increment_cartesian=self.increment_cartesian,
                      increment_stroke=self.increment_stroke,
                      increment_action=self.increment_action,
                      following_error_m=self.following_error_m,
                      following_error_time_s=self.following_error_time_s,
                      following_error_action=self.following_error_action,
                      frozen_channel_s=self.frozen_channel_s, sensor_action=self.sensor_action,
                      rated_speed_m_s=RATED_SPEED_M_S.get(geometry.name, 0.05))


def _load_envelope(geometry: Geometry, fraction: float) -> list[float]:
    """Largest |load| per Cartesian DOF that actuator forces within ``fraction``
    of their ratings exert at zero pose (N, N·m)."""
    kinematics = Kinematics(geometry)
    zero = np.zeros(6)
    columns = [kinematics.loads_to_cartesian(np.eye(6)[j] * fraction * geometry.force_capacity_n[j], zero)
               for j in range(6)]
    return np.sum(np.abs(columns), axis=0).tolist()


def describe_violations(limits: Limits, strokes, forces, pose, loads) -> list[str]:
    """Each channel of the present state outside ``limits``, as "kind channel =
    value beyond bound" (SI units); empty when the state is inside every band."""
    return [f"{e.kind.value} {e.channel} = {e.value:.6g} beyond {e.limit:.6g}"
            for e in limits.violations(strokes, forces, pose, loads)]
