"""One validated description of a simulated box and its specimen (DESIGN §5).

Defaults describe the 1/5th-scale box of the report: Moog G631 valves, Trans-Tek
LVDTs, SML-1000 load cells (§3.3.2), 18-bit acquisition, and the Krypton DMM
external measurement with ±0.02 mm noise (§3.5).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

Six = tuple[float, float, float, float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class ActuatorModel(_Strict):
    """Analog proportional loop, servo valve and oil column of each actuator.

    Valve opening i = Kp·(command − stroke) + null offset (saturating at ±1)
    reaches the spool through a first-order lag; the piston speed is
    v = v_max·g(pressure)·i_spool·√(1 ∓ f/f_stall) − c_leak·f, so a reaction
    force f leaves a residual stroke error ≈ c_leak·f/(v_max·Kp) that a
    proportional loop never removes (report Fig. 5.4).
    """

    proportional_gain_per_m: float = Field(800.0, gt=0, description="Kp: valve opening per m of error")
    max_speed_m_s: float = Field(0.05, gt=0, description="piston speed at full valve opening")
    spool_time_constant_s: float = Field(0.005, gt=0)
    leakage_m_s_per_n: float = Field(4.0e-6, ge=0, description="c_leak: speed lost per N of load")
    stall_force_factor: float = Field(1.5, gt=1, description="stall force / rated force at high pressure")
    low_pressure_ratio: float = Field(0.25, gt=0, lt=1, description="supply pressure at low / high")
    null_offset: Six = Field((0.004, -0.003, 0.002, -0.004, 0.003, -0.002),
                             description="valve opening at zero error (servo-valve null)")

    @field_validator("null_offset")
    @classmethod
    def _small_null(cls, value: Six) -> Six:
        if any(abs(v) >= 0.2 for v in value):
            raise ValueError("null offsets must be below 0.2 of full valve opening")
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


class SpecimenModel(_Strict):
    """The specimen at the control point (see ``control_worker.simulation.specimens``).

    ``attached``: bolted on at power-up, its zero the platform's true rest pose
    (``initial_strokes_m`` on the true geometry), so it starts unloaded; false
    leaves it off until ``SimulatedBox.attach_specimen()``.
    """

    kind: Literal["none", "linear-beam-column", "rc-pier", "bolted-angle-column"] = "rc-pier"
    params: dict[str, float] = Field(default_factory=dict)
    attached: bool = Field(True, strict=True, description="attached at power-up")


class SimulatedBoxConfig(_Strict):
    """Everything the simulated box needs; unknown keys are errors."""

    preset: str = "fifth-scale-left"
    initial_length_errors_m: Six = Field((0.0,) * 6, description="true l0 − nominal l0")
    attachment_point_m: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.0), description="specimen top relative to the platform centre")
    initial_strokes_m: Six = Field((0.0,) * 6, description="stroke of each actuator at power-up")
    actuators: ActuatorModel = ActuatorModel()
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
