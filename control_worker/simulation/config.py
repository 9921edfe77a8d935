"""One validated description of a simulated box and its specimen (DESIGN §5).

Defaults describe the 1/5th-scale box of the report: Moog G631 valves, Trans-Tek
LVDTs, SML-1000 load cells (§3.3.2), 18-bit acquisition, and the Krypton DMM
external measurement with ±0.02 mm noise (§3.5).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Six = tuple[float, float, float, float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ActuatorModel(_Strict):
    """Command DAC, analog proportional loop, servo valve, oil column and piston
    of each actuator (``control_worker.simulation.hydraulics`` has the equations).

    Valve opening i = Kp·(command − LVDT reading) + null offset (saturating at
    ±1) reaches the spool through a first-order lag. The valve's load flow
    follows the orifice law with the load pressure p_L, Q = A·v_max·√(Ps/Ps,high)
    ·i·√(1 − sgn(i)·p_L/Ps); the oil column between valve and piston is a
    spring of β·A²·(1/V_A + 1/V_B) with chamber volumes V = V_dead + A·(h ± x);
    the piston (and the platform's share of the mass) moves under A·p_L minus
    the reaction force and seal damping. Cross-port leakage C_l·p_L with
    C_l = c_leak·A² leaves a residual stroke error ≈ c_leak·f/(v_max·Kp) that a
    proportional loop never removes (report Fig. 5.4).

    Where the values come from (defaults: the 1/5th-scale box):

    - ``supply_pressure_pa``: 3000 psi, the 1/5th-scale facility's HPS (§3.3.2).
      With ``stall_force_factor`` it sets the piston area A = 1.5·F_rated/Ps
      (3.2 cm² for the 4.45 kN actuators).
    - ``max_speed_m_s``, ``proportional_gain_per_m``: the loop gain Kp·v_max
      = 40 1/s gives the ~6 Hz actuator bandwidth quasi-static testing uses.
    - ``bulk_modulus_pa``: 700 MPa, the design value for the *effective* bulk
      modulus of mineral oil with hoses and entrained air (about half the oil's
      own 1.4-1.6 GPa; Merritt, Hydraulic Control Systems, 1967, §3.2).
    - ``dead_volume_ratio``: oil outside the swept bore (valve manifold passages,
      transducer bore, fittings) as a fraction of a chamber's swept volume at
      mid-stroke; 0.5 makes the oil column 12 kN/mm on a Z actuator, of the order
      of the RC pier's axial stiffness per Z actuator (22.7 kN/mm over three).
    - ``piston_mass_kg``: piston, rod, swivel and in-line load cell of a 4.45 kN
      actuator.
    - ``seal_damping_n_s_per_m``: viscous seal friction (40 N at 10 mm/s, 1 % of
      the rating); with it the oil-column resonance (~130 Hz) has a damping
      ratio of ~0.1, as servo-hydraulic actuators typically do, and the loop
      gain stays well below 2·ζ·ω_h (Merritt §7).
    - ``leakage_m_s_per_n``: c_leak, fitted to the residual errors of Fig. 5.4
      (the report's observed magnitude; the physical C_l follows from A).
    - ``dac_bits``: the analog controller's command input (±10 V over the
      stroke range) driven by a 16-bit DAC: 1.55 µm steps on X, 0.78 µm on Z.
    """

    proportional_gain_per_m: float = Field(800.0, gt=0, description="Kp: valve opening per m of error")
    max_speed_m_s: float = Field(0.05, gt=0, description="piston speed at full valve opening")
    spool_time_constant_s: float = Field(0.005, gt=0)
    leakage_m_s_per_n: float = Field(4.0e-6, ge=0, description="c_leak: speed lost per N of load")
    stall_force_factor: float = Field(1.5, gt=1, description="stall force / rated force at high pressure")
    low_pressure_ratio: float = Field(0.25, gt=0, lt=1, description="supply pressure at low / high")
    null_offset: Six = Field((0.004, -0.003, 0.002, -0.004, 0.003, -0.002),
                             description="valve opening at zero error (servo-valve null)")
    supply_pressure_pa: float = Field(20.7e6, gt=0, description="supply pressure at high pressure, Pa")
    bulk_modulus_pa: float = Field(7.0e8, gt=1e7, le=2e9, description="effective bulk modulus, oil and hoses")
    dead_volume_ratio: float = Field(0.5, gt=0.05, le=10, description="dead volume / swept volume per chamber")
    piston_mass_kg: float = Field(1.5, gt=0, description="piston, rod, swivel and load cell")
    seal_damping_n_s_per_m: float = Field(4000.0, ge=0, description="viscous seal friction")
    dac_bits: int = Field(16, ge=8, le=24, description="command DAC resolution over ± the stroke range")

    @field_validator("null_offset")
    @classmethod
    def _small_null(cls, value: Six) -> Six:
        if any(abs(v) >= 0.2 for v in value):
            raise ValueError("null offsets must be below 0.2 of full valve opening")
        return value


class PlatformModel(_Strict):
    """The loading platform's rigid-body mass at the control point.

    Defaults: the 1/5th-scale box. The full-scale box weighs ~35 t (§3.3.1),
    280 kg scaled by (1/5)³, of which the platform is taken as ~45 kg; the
    inertias are those of a 0.6 m square plate of that mass.
    Its weight is taken as tared: the load cells are zeroed with the platform hanging.
    """

    mass_kg: float = Field(45.0, gt=0)
    inertia_kg_m2: tuple[float, float, float] = Field((1.4, 1.4, 2.7), description="about x, y, z")

    @field_validator("inertia_kg_m2")
    @classmethod
    def _positive_inertia(cls, value):
        if any(v <= 0 for v in value):
            raise ValueError("platform inertias must be positive")
        return value


class SensorModel(_Strict):
    """LVDTs, load cells and the external pose measurement."""

    lvdt_noise_m: float = Field(1.5e-6, ge=0, description="standard deviation")
    load_cell_noise_n: float = Field(2.0, ge=0, description="standard deviation")
    adc_bits: int = Field(18, ge=8, le=24)
    load_cell_range_factor: float = Field(2.0, gt=0, description="full scale / rated force")
    external_noise_m: float = Field(0.01e-3, ge=0,
                                    description="σ of the external measurement (±0.02 mm at 2σ)")
    external_arm_m: float = Field(0.25, gt=0,
                                  description="target spacing that turns position noise into rotation noise")


class KinematicErrorModel(_Strict):
    """Errors the six-length calibration does not model, drawn from ``seed``
    (``control_worker.simulation.errors``); all zero by default."""

    pin_sigma_m: float = Field(0.0, ge=0, le=0.005, description="σ of each pin coordinate, m")
    lvdt_gain_sigma: float = Field(0.0, ge=0, le=0.02, description="σ of each LVDT's relative gain error")
    frame_sigma_m: float = Field(0.0, ge=0, le=0.01, description="σ of the instrument frame's offset, m")
    frame_sigma_rad: float = Field(0.0, ge=0, le=0.02, description="σ of the instrument frame's angles, rad")
    external_bias_m: float = Field(0.0, ge=0, le=0.001,
                                   description="σ of the external readings' constant bias, m")
    seed: int = 0


# The damper's largest stable tangent damping per DOF (N·s/m, N·m·s/rad) at 1 kHz
# on the 1/5th-scale box: half the measured stability limits (DamperModel).
STABLE_DAMPING: Six = (50e3, 50e3, 25e3, 1.5e3, 1.5e3, 3e3)
# The longest plant tick (s) the bounds hold at: a damped box refuses a longer one.
DAMPER_MAX_TICK_S = 1e-3
# Where a damper's law must hold exactly: from 1 mm/s to the actuators' 50 mm/s,
# rotations over a 0.25 m arm (m/s or rad/s, per DOF).
DAMPER_SPEED_RANGE: tuple[Six, Six] = ((1e-3,) * 3 + (4e-3,) * 3, (0.05,) * 3 + (0.2,) * 3)


class DamperModel(_Strict):
    """A viscous damper in parallel with the specimen (``specimens.ParallelDamper``).

    It models a fluid viscous damper or a viscoelastic device between the floor
    and the platform, beside the column: per DOF ``[x, y, z, rx, ry, rz]`` of the
    control point it adds F = c·|v|^α·sign(v) to the specimen's loads, v the
    platform's velocity at the control point relative to the floor (the
    specimen's motion over the last tick). With α = 1 (a linear viscous damper)
    ``damping`` is in N·s/m on translations and N·m·s/rad on rotations; with
    another α in N·(s/m)^α and N·m·(s/rad)^α. A damper rated for its force F at
    the speed v has c = F/v^α.

    The force comes from the last tick's velocity (explicit), which is stable
    only while the tangent damping dF/dv stays below what the platform's mass
    takes in one tick. Measured at 1 kHz on the 1/5th-scale box (45 kg platform)
    with the RC pier and the welded column, a linear damper on one DOF goes
    unstable above 108 and 103 kN·s/m in x, 98 in y, 94 and 51 in z (the welded
    column's axial 125 kN/mm stiffens the z mode), 3.1-3.2 kN·m·s/rad in rx and
    ry, 5.9-6.1 in rz. ``STABLE_DAMPING`` is half of that (25 kN·s/m in z):
    with every DOF at it the box stays stable with each specimen kind, at low
    pressure and with the attachment point 0.15 m off. A damper whose tangent
    exceeds it at a speed of ``DAMPER_SPEED_RANGE`` (1 to 50 mm/s, 4 to
    200 mrad/s) is refused here; within that range the law holds exactly, and
    outside it the box keeps the tangent within ``STABLE_DAMPING`` (α < 1 turns
    linear near rest, where its tangent grows without bound and would chatter;
    α > 1 turns linear above the actuators' speed). The stable tangent falls with
    a longer tick (these bounds diverge at 500 Hz), so a damped box refuses
    ticks longer than ``DAMPER_MAX_TICK_S`` (1 ms).
    """

    damping: Six = Field((0.0,) * 6, description="c per DOF: N·s/m (x, y, z), N·m·s/rad (rx, ry, rz) at α = 1")
    exponent: float = Field(1.0, ge=0.2, le=2.0, description="α of F = c·|v|^α·sign(v); 1 is linear viscous")

    @field_validator("damping")
    @classmethod
    def _non_negative(cls, value: Six) -> Six:
        if any(not c >= 0 for c in value):
            raise ValueError(f"damping must be >= 0 per DOF (a damper dissipates), got {list(value)}")
        return value

    @model_validator(mode="after")
    def _stable(self) -> DamperModel:
        alpha = self.exponent
        for axis, (c, bound, low, high) in enumerate(zip(self.damping, STABLE_DAMPING, *DAMPER_SPEED_RANGE)):
            # The tangent α·c·v^(α−1) (the secant c·v^(α−1) for α < 1) is largest at an end of the range.
            tangent = max(1.0, alpha) * c * max(low ** (alpha - 1), high ** (alpha - 1))
            if tangent > bound:
                name = ("x", "y", "z", "rx", "ry", "rz")[axis]
                raise ValueError(
                    f"damping {c:g} in {name} at exponent {alpha:g} is a tangent damping of {tangent:.3g} "
                    f"within {low:g}-{high:g} {'m/s' if axis < 3 else 'rad/s'}, above the {bound:g} the "
                    f"simulated box integrates stably at 1 kHz")
        return self


class SpecimenModel(_Strict):
    """The specimen at the control point (see ``control_worker.simulation.specimens``).

    ``attached``: bolted on at power-up, its zero the platform's true rest pose
    (``initial_strokes_m`` on the true geometry), so it starts unloaded; false
    leaves it off until ``SimulatedBox.attach_specimen()``. ``damper``: a viscous
    damper in parallel with it (:class:`DamperModel`), or none.
    """

    kind: Literal["none", "linear-beam-column", "rc-pier", "bolted-angle-column"] = "rc-pier"
    params: dict[str, float] = Field(default_factory=dict)
    attached: bool = Field(True, strict=True, description="attached at power-up")
    damper: DamperModel | None = Field(None, description="a viscous damper in parallel, or none")


class SimulatedBoxConfig(_Strict):
    """Everything the simulated box needs; unknown keys are errors."""

    preset: str = "fifth-scale-left"
    initial_length_errors_m: Six = Field((0.0,) * 6, description="true l0 − nominal l0")
    attachment_point_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="specimen top relative to the platform centre")
    initial_strokes_m: Six = Field((0.0,) * 6, description="stroke of each actuator at power-up")
    actuators: ActuatorModel = ActuatorModel()
    platform: PlatformModel = PlatformModel()
    sensors: SensorModel = SensorModel()
    specimen: SpecimenModel = SpecimenModel()
    errors: KinematicErrorModel = KinematicErrorModel()
    seed: int = 0

    @field_validator("initial_length_errors_m")
    @classmethod
    def _plausible_errors(cls, value: Six) -> Six:
        if any(abs(v) > 0.02 for v in value):
            raise ValueError("initial-length errors above 20 mm are not a calibration problem")
        return value
