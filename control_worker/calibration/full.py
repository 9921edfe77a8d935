"""Full kinematic calibration: pins, initial lengths, LVDT gains, instrument frame.

Beyond the report's six-length method (§4.3-4.4), which assumes the pins are
where the drawings put them, the LVDTs read true strokes and the external
instrument measures in box axes, this identifies 54 parameters θ relative to
the nominal box:

- δq_j, δp_j: every coordinate of the six base and six platform pins (36), m;
- δl0_j: the initial lengths (6), m;
- g_j: the LVDT gains, reading = (1 + g_j)·stroke (6);
- (d_f, φ_f): the instrument frame, which reports a box pose (t, Ψ) as
  (R_f·t + d_f, R_f·Ψ) with R_f = Ψ(φ_f) (6, m and rad). A constant bias of the
  readings is absorbed here (exactly in position, to first order in rotation).

Model (implicit, in actuator space). At stop k the instrument reads m_k and the
LVDTs r_k. The box pose is t_k = R_fᵀ(m_k,t − d_f), Ψ_k = R_fᵀ Ψ(m_k,θ); Eq. (4.9)
with the pins of θ gives the lengths l_j(k) = |t_k − (I − Ψ_k) r0j + p0j − q0j|
(r0j = p0j − v0), and the predicted reading is (1 + g_j)(l_j(k) − l0_j). The
residuals predicted − r_k are minimised by Levenberg-Marquardt with a central-
difference Jacobian, columns scaled by each parameter's expected size.

Identifiability. A rigid motion of all base pins together with the inverse
motion of the instrument frame changes no residual: a six-dimensional null
space, the gauge. It is fixed by defining the box frame as the one in which
the base pins fit their drawing best, i.e. the base-pin corrections have no
rigid-motion part (``control_worker.rigid_motion``); the remaining 48
parameters must give a full-rank Jacobian whose condition number (scaled
columns) stays below ``max_condition``, else nothing is adopted. The SVD of
the unconstrained 54-column Jacobian is reported: its null space and, per
parameter, whether it lies outside it (identifiable on its own) or not (only
within the gauge).

Pose design. Candidate poses are drawn uniformly within ``workspace_fraction``
of the Table 3.1 capacity per axis, kept when their strokes stay within
``stroke_fraction`` of the limits; from them ``poses`` are chosen greedily for
D-optimality (each pick maximises det(JᵀJ) of the gauge-fixed, scaled
Jacobian at the nominal box, by the determinant lemma), which spreads the
poses over the workspace corners where the pin errors show.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from control_worker.calibration.corrected_daq import GainCorrectedDaq
from control_worker.calibration.procedure import move, read_point
from control_worker.calibration.sensitivity import CalibrationError
from control_worker.calibration.verification import cartesian_capacity
from control_worker.control.ramp_hold import RampHoldSettings
from control_worker.control.step_runner import StepRunner
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, Geometry
from control_worker.kinematics import Kinematics, rotation_matrices, rotation_matrix
from control_worker.rigid_motion import rigid_motion_basis

PARAMETER_COUNT = 54
GAUGE_DIMENSION = 6
DIFFERENCE_STEP = 1e-6     # m, rad or gain: central differences of a smooth model, ~1e-9 relative
NULL_RTOL = 1e-7           # singular values below NULL_RTOL·σ_max are the null space
IN_NULL_SPACE = 1e-3       # a parameter whose unit vector projects more than this on it is not identifiable
# Expected size of each group, to scale the Jacobian's columns.
SCALE_PIN_M, SCALE_LENGTH_M, SCALE_GAIN, SCALE_FRAME_M, SCALE_FRAME_RAD = 5e-4, 1e-3, 2e-3, 1e-3, 1e-3


def parameter_names() -> list[str]:
    """Names of θ in order: base and platform pins, initial lengths, LVDT gains, frame."""
    pins = [f"{side}_pin_{a}_{c}" for side in ("base", "platform") for a in ACTUATOR_NAMES for c in "xyz"]
    return (pins + [f"initial_length_{a}" for a in ACTUATOR_NAMES] + [f"lvdt_gain_{a}" for a in ACTUATOR_NAMES]
            + [f"instrument_frame_{d}" for d in DOF_NAMES])


def parameter_scale() -> np.ndarray:
    """Expected size of each parameter of θ (column scaling), shape (54,)."""
    return np.array([SCALE_PIN_M] * 36 + [SCALE_LENGTH_M] * 6 + [SCALE_GAIN] * 6
                    + [SCALE_FRAME_M] * 3 + [SCALE_FRAME_RAD] * 3)


class FullCalibrationSettings(BaseModel):
    """Pose design, measurement and solver settings of the full calibration."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    poses: int = Field(36, ge=9, le=500, description="identification poses (6 rows each, 48 unknowns)")
    candidates: int = Field(1500, ge=50, le=20000, description="random candidates the design picks from")
    workspace_fraction: float = Field(0.5, gt=0, le=1, description="of the Table 3.1 capacity per axis")
    stroke_fraction: float = Field(0.9, gt=0, le=0.98, description="of the stroke limits")
    seed: int = Field(0, description="seed of the candidate poses")
    step: RampHoldSettings = RampHoldSettings(ramp_time_s=0.5, hold_time_s=0.2)
    samples: int = Field(200, ge=2, description="external readings averaged per stop")
    max_iterations: int = Field(20, ge=1)
    max_condition: float = Field(1e4, gt=1, description="of the gauge-fixed scaled Jacobian")


@dataclass(frozen=True)
class KinematicModel:
    """The nominal box and the gauge: θ ↦ predicted LVDT readings."""

    nominal: Geometry
    control_point_m: np.ndarray

    def gauge_basis(self) -> np.ndarray:
        """T, shape (54, 48): θ = T·z has base-pin corrections free of rigid motion."""
        rigid = rigid_motion_basis(self.nominal.base_pins_m)
        complement = np.linalg.svd(np.eye(18) - rigid @ rigid.T)[0][:, :18 - GAUGE_DIMENSION]
        out = np.zeros((PARAMETER_COUNT, PARAMETER_COUNT - GAUGE_DIMENSION))
        out[:18, :12] = complement
        out[18:, 12:] = np.eye(PARAMETER_COUNT - 18)
        return out

    def geometry(self, theta) -> Geometry:
        """The box of θ (pins and initial lengths; gains and frame are not geometry)."""
        g = self.nominal
        return Geometry(g.name, g.base_pins_m + theta[:18].reshape(6, 3),
                        g.platform_pins_m + theta[18:36].reshape(6, 3), g.stroke_limit_m,
                        g.force_capacity_n, g.initial_lengths_m + theta[36:42])

    def readings(self, theta, instrument_poses) -> np.ndarray:
        """Predicted LVDT readings (n, 6), m, at instrument poses (n, 6) for θ (Eq. 4.9)."""
        g = self.nominal
        base = g.base_pins_m + theta[:18].reshape(6, 3)
        arms = g.platform_pins_m + theta[18:36].reshape(6, 3) - self.control_point_m       # r0j (Eq. 4.5)
        frame = rotation_matrix(*theta[51:54])
        rotations = np.einsum("ba,nbc->nac", frame, rotation_matrices(instrument_poses[:, 3:]))
        translations = (instrument_poses[:, :3] - theta[48:51]) @ frame
        vec = (np.einsum("nab,jb->nja", rotations, arms) + (self.control_point_m - base)
               + translations[:, None, :])
        lengths = np.sqrt(np.einsum("nja,nja->nj", vec, vec))
        return (1.0 + theta[42:48]) * (lengths - (g.initial_lengths_m + theta[36:42]))

    def jacobian(self, theta, instrument_poses) -> np.ndarray:
        """∂(readings)/∂θ by central differences, shape (6n, 54)."""
        out = np.empty((6 * len(instrument_poses), PARAMETER_COUNT))
        for k in range(PARAMETER_COUNT):
            step = np.zeros(PARAMETER_COUNT)
            step[k] = DIFFERENCE_STEP
            out[:, k] = (self.readings(theta + step, instrument_poses)
                         - self.readings(theta - step, instrument_poses)).reshape(-1) / (2.0 * DIFFERENCE_STEP)
        return out


def random_poses(geometry: Geometry, count: int, rng: np.random.Generator, workspace_fraction: float,
                 stroke_fraction: float, control_point_m=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``count`` poses uniform within ``workspace_fraction`` of the capacity whose nominal
    strokes stay within ``stroke_fraction`` of the limits, shape (count, 6), m and rad."""
    kin = Kinematics(geometry, control_point_m)
    span = cartesian_capacity(geometry) * workspace_fraction
    chosen: list[np.ndarray] = []
    for _ in range(200):
        trial = rng.uniform(-1.0, 1.0, (4 * count, 6)) * span
        inside = np.all(np.abs(kin.inverse_many(trial)) <= stroke_fraction * geometry.stroke_limit_m, axis=1)
        chosen.extend(trial[inside])
        if len(chosen) >= count:
            return np.array(chosen[:count])
    raise CalibrationError("the workspace fraction asked for leaves too few poses within the strokes")


def design_poses(model: KinematicModel, settings: FullCalibrationSettings,
                 admissible: Callable[[np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """D-optimal identification poses from random candidates (see the module docstring), (n, 6).

    ``admissible`` (poses (n, 6) -> mask) drops candidates first, e.g. those
    beyond a worker's limit bands; raises :class:`CalibrationError` when fewer
    than ``settings.poses`` remain.
    """
    rng = np.random.default_rng(settings.seed)
    candidates = random_poses(model.nominal, settings.candidates, rng, settings.workspace_fraction,
                              settings.stroke_fraction, model.control_point_m)
    if admissible is not None:
        candidates = candidates[admissible(candidates)]
        if len(candidates) < settings.poses:
            raise CalibrationError(f"only {len(candidates)} of {settings.candidates} candidate poses are within "
                                   f"the limits, {settings.poses} needed: widen the limits or use fewer poses")
    gauge = model.gauge_basis()
    scale = gauge * parameter_scale()[:, None]                   # z in expected-size units
    blocks = (model.jacobian(np.zeros(PARAMETER_COUNT), candidates) @ scale).reshape(len(candidates), 6, -1)
    information = 1e-6 * np.eye(scale.shape[1])      # a weak prior, so det(JᵀJ) exists from the first pick
    picked: list[int] = []
    for _ in range(settings.poses):
        inverse = np.linalg.inv(information)
        lemma = np.eye(6) + np.einsum("cip,pq,cjq->cij", blocks, inverse, blocks)
        gain = np.linalg.slogdet(lemma)[1]
        gain[picked] = -np.inf
        best = int(np.argmax(gain))
        picked.append(best)
        information = information + blocks[best].T @ blocks[best]
    return candidates[picked]


@dataclass(frozen=True)
class Identification:
    """θ and what the data say about it.

    Attributes
    ----------
    theta : ndarray, shape (54,)
        Identified parameters (gauge fixed), SI.
    rank : int
        Rank of the gauge-fixed Jacobian (48 asked).
    condition_number : float
        Its condition number, columns scaled by :func:`parameter_scale`.
    singular_values : ndarray
        Of the unconstrained scaled Jacobian (54), descending.
    null_space : ndarray, shape (54, k)
        Its null space in scaled units: the gauge.
    identifiable : ndarray of bool, shape (54,)
        Parameter outside the null space.
    residual_rms_m : float
        RMS of the reading residuals at the solution.
    iterations : int
    """

    theta: np.ndarray
    rank: int
    condition_number: float
    singular_values: np.ndarray
    null_space: np.ndarray
    identifiable: np.ndarray
    residual_rms_m: float
    iterations: int


def reading_whitening(model: KinematicModel, instrument_poses, pose_sigma, reading_sigma) -> np.ndarray:
    """W_k = chol(Σ_k)⁻¹ per stop, shape (n, 6, 6), so W_k·residual_k has unit covariance.

    Σ_k = D_k·diag(σ_pose²)·D_kᵀ + diag(σ_reading²), D_k = ∂(readings)/∂(instrument pose)
    at the nominal box: the instrument's noise, above all its rotation noise
    times the pin arms, reaches the residuals through D_k (errors in variables,
    linearised). A floor of (1 nm)² keeps Σ_k positive definite.
    """
    theta = np.zeros(PARAMETER_COUNT)
    poses = np.asarray(instrument_poses, dtype=float)
    derivative = np.empty((len(poses), 6, 6))
    for c in range(6):
        step = np.zeros(6)
        step[c] = DIFFERENCE_STEP
        derivative[:, :, c] = (model.readings(theta, poses + step)
                               - model.readings(theta, poses - step)) / (2.0 * DIFFERENCE_STEP)
    covariance = np.einsum("nic,nc,njc->nij", derivative, np.asarray(pose_sigma) ** 2, derivative)
    covariance += np.eye(6)[None] * (np.asarray(reading_sigma) ** 2 + 1e-18)[:, None, :]
    return np.linalg.inv(np.linalg.cholesky(covariance))


def identify(model: KinematicModel, instrument_poses, readings, settings: FullCalibrationSettings,
             pose_sigma=None, reading_sigma=None) -> Identification:
    """Levenberg-Marquardt on the gauge-fixed θ; raises :class:`CalibrationError` when
    the Jacobian is rank deficient or ill-conditioned (nothing is identified).

    With ``pose_sigma`` and ``reading_sigma`` (n, 6: standard errors of each
    stop's mean instrument pose and LVDT readings) the residuals are weighted
    by :func:`reading_whitening`; the rank and condition checks are on the
    unweighted Jacobian, a property of the poses alone.
    """
    poses, observed = np.asarray(instrument_poses, dtype=float), np.asarray(readings, dtype=float)
    if poses.ndim != 2 or poses.shape[1] != 6 or observed.shape != poses.shape or len(poses) < 9:
        raise CalibrationError("the full calibration needs at least 9 stops (54 parameters) of six pose "
                               "values and six readings each")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(observed))):
        raise CalibrationError("the calibration measurements contain NaN or Inf")
    if (pose_sigma is None) != (reading_sigma is None):
        raise CalibrationError("give both the pose and the reading standard errors, or neither")
    weights = None if pose_sigma is None else reading_whitening(model, poses, pose_sigma, reading_sigma)

    def weighted(values: np.ndarray) -> np.ndarray:
        """(6n,) or (6n, m) rows, stop by stop through W_k."""
        if weights is None:
            return values
        shaped = values.reshape(len(poses), 6, -1)
        return np.einsum("nij,njm->nim", weights, shaped).reshape(values.shape)

    columns = model.gauge_basis() * parameter_scale()[:, None]      # θ = columns · z
    theta = np.zeros(PARAMETER_COUNT)
    residual = weighted((model.readings(theta, poses) - observed).reshape(-1))
    cost, damping, iterations = float(residual @ residual), 1e-3, 0
    for iterations in range(1, settings.max_iterations + 1):
        jac = model.jacobian(theta, poses) @ columns
        if iterations == 1:       # the checks: on the unweighted Jacobian
            singular = np.linalg.svd(jac, compute_uv=False)
            rank = int(np.sum(singular > NULL_RTOL * singular[0]))
            condition = float(singular[0] / singular[-1]) if singular[-1] > 0 else math.inf
            if rank < jac.shape[1] or condition > settings.max_condition:
                raise CalibrationError(
                    f"the gauge-fixed Jacobian has rank {rank} of {jac.shape[1]} and condition number "
                    f"{condition:.3g} (limit {settings.max_condition:g}): the poses do not identify "
                    "every parameter; use more poses or a larger workspace fraction")
        jac = weighted(jac)
        normal, gradient = jac.T @ jac, jac.T @ residual
        while True:
            step = -np.linalg.solve(normal + damping * np.diag(np.diag(normal)), gradient)
            trial = theta + columns @ step
            trial_residual = weighted((model.readings(trial, poses) - observed).reshape(-1))
            trial_cost = float(trial_residual @ trial_residual)
            if trial_cost <= cost or damping > 1e8:
                break
            damping *= 10.0
        improvement = cost - trial_cost
        if trial_cost <= cost:
            theta, residual, cost, damping = trial, trial_residual, trial_cost, max(damping / 10.0, 1e-9)
        if improvement <= 1e-10 * cost or np.max(np.abs(step)) < 1e-9:
            break
    full = model.jacobian(theta, poses) * parameter_scale()[None, :]
    _, values, vt = np.linalg.svd(full, full_matrices=False)
    null = vt[values < NULL_RTOL * values[0]].T
    identifiable = np.linalg.norm(null, axis=1) < IN_NULL_SPACE
    rms = float(np.sqrt(np.mean((model.readings(theta, poses) - observed) ** 2)))
    return Identification(theta, rank, condition, values, null, identifiable, rms, iterations)


@dataclass(frozen=True)
class FullCalibrationResult:
    """The poses driven, the identification and the calibrated box."""

    model: KinematicModel
    poses: np.ndarray                 # designed poses, (n, 6)
    identification: Identification

    @property
    def geometry(self) -> Geometry:
        return self.model.geometry(self.identification.theta)

    @property
    def lvdt_gains(self) -> np.ndarray:
        return self.identification.theta[42:48].copy()

    def parameters(self, true_theta=None) -> list[dict]:
        """Per parameter: name, identified, identifiable and, when known, true (SI)."""
        ident = self.identification
        out = []
        for k, name in enumerate(parameter_names()):
            entry = {"name": name, "identified": float(ident.theta[k]), "identifiable": bool(ident.identifiable[k])}
            if true_theta is not None:
                entry["true"] = float(true_theta[k])
            out.append(entry)
        return out

    def to_dict(self) -> dict:
        ident = self.identification
        return {"identification_poses": self.poses.tolist(), "identification_rank": ident.rank,
                "identification_condition_number": ident.condition_number,
                "singular_values": ident.singular_values.tolist(),
                "null_space_dimension": int(ident.null_space.shape[1]),
                "gauge": "a rigid motion of all base pins with the instrument frame: fixed by "
                         "base-pin corrections free of rigid motion",
                "residual_rms_m": ident.residual_rms_m, "solver_iterations": ident.iterations,
                "calibrated_geometry": self.geometry.to_dict(), "lvdt_gains": self.lvdt_gains.tolist()}


def calibrate_full(runner: StepRunner, measure: Callable[[], np.ndarray],
                   settings: FullCalibrationSettings | None = None,
                   on_progress: Callable[[int, int, str], None] | None = None) -> FullCalibrationResult:
    """Drive the designed poses on ``runner``'s box, read LVDTs and instrument, identify θ.

    Poses are reached by stroke commands of the nominal inverse (only the
    readings matter, not where exactly the box ends). The box ends at zero
    stroke with its kinematics unchanged: :func:`adopt_calibration` makes it
    use the result. ``on_progress(done, total, what)`` is told before every
    move (the n poses, then back to zero) and once after the last.
    """
    settings = settings or FullCalibrationSettings()
    kin = runner.kinematics
    model = KinematicModel(kin.geometry, kin.control_point_m)
    poses = design_poses(model, settings)
    moves = len(poses) + 1

    def tell(done: int, what: str) -> None:
        if on_progress is not None:
            on_progress(done, moves, what)

    readings = []
    for k, stroke_target in enumerate(kin.inverse_many(poses)):
        tell(k, f"pose {k + 1} of {len(poses)}")
        move(runner, stroke_target, settings.step, cartesian=False)
        readings.append(read_point(runner, measure, settings.samples))
    tell(len(poses), "back to zero")
    move(runner, np.zeros(6), settings.step, cartesian=False)
    tell(moves, "identifying")
    identification = identify(model, [r.pose for r in readings], [r.strokes for r in readings], settings,
                              [r.pose_error for r in readings], [r.stroke_error for r in readings])
    return FullCalibrationResult(model, poses, identification)


def adopt_calibration(runner: StepRunner, result: FullCalibrationResult) -> None:
    """Make ``runner`` use the identified geometry and LVDT gains, where the box is.

    Its DAQ is wrapped in a :class:`GainCorrectedDaq` (replacing an earlier
    correction) and its kinematics replaced (:meth:`StepRunner.set_kinematics`).
    Called with the box at zero stroke (where :func:`calibrate_full` leaves it)
    the command changes by the gain times the integrator's few µm: no jump.
    """
    daq = runner.daq.daq if isinstance(runner.daq, GainCorrectedDaq) else runner.daq
    runner.daq = GainCorrectedDaq(daq, result.lvdt_gains)
    runner.set_kinematics(Kinematics(result.geometry, runner.kinematics.control_point_m))
