"""``lbcb-om calibrate``: external calibration on the simulated box.

The simulated box (no specimen) gets true initial lengths that differ from the
nominal ones by ``--inject-errors`` (m, X1,X2,Y1,Z1,Z2,Z3) and, optionally, the
errors the report's method does not model (``simulation/errors.py``): pin
positions (``--pin-errors``, σ per coordinate, m), LVDT gains (``--gain-errors``,
relative σ), the external instrument's frame (``--frame-error``, σ m and rad)
and a constant bias of its readings (``--bias``, σ m), all drawn from ``--seed``.
The controller starts from the nominal geometry. The command verifies the box
by single-axis moves (report §4.4.3) and by combined moves to poses that no
calibration uses (``--verification-poses``, drawn within half the Table 3.1
capacity and measured by the simulation's true pose), calibrates it with
``--method lengths`` (the stroke paths of Table 4.1, §4.4.1-4.4.2) or
``--method full`` (pins, lengths, gains and instrument frame from D-optimal
poses, ``control_worker.calibration.full``) and verifies again. ``--json``
prints one document in SI units (crosstalk in the report's mm and degree
ratios); the table shows mm and degrees. A negative first value needs the
``=`` form: ``--inject-errors=-1e-3,...``.

On a terminal (not ``--json``) a bar on stderr counts the stops of every phase
(verification, held-out poses, calibration, both again). Ctrl-C holds the box
where it is and exits 130 with one line on stderr and nothing on stdout.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from pydantic import ValidationError

from backend.cli.progress import Phases, ProgressBar, progress_bar, say_interrupted
from control_worker.calibration.full import (FullCalibrationSettings, adopt_calibration, calibrate_full,
                                             random_poses)
from control_worker.calibration.procedure import CalibrationSettings, calibrate
from control_worker.calibration.sensitivity import compute_sensitivity
from control_worker.calibration.verification import DISPLAY_UNITS, VERIFICATION_STOPS, verify, verify_poses
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, PRESETS, preset
from control_worker.scenarios import start_box
from control_worker.simulation.box import SimulatedBox
from control_worker.simulation.config import (KinematicErrorModel, SensorModel, SimulatedBoxConfig,
                                              SpecimenModel)

_MM = 1e3
_UNIT = ("mm",) * 3 + ("deg",) * 3
METHODS = ("lengths", "full")
VERIFICATION_WORKSPACE = 0.5     # held-out poses within this share of the Table 3.1 capacity
VERIFICATION_STROKES = 0.8       # ... and of the stroke limits
VERIFICATION_SAMPLES = 50        # true-pose readings averaged per held-out stop
VERIFICATION_SEED = 10_000       # held-out poses come from seed + this, never the design's stream


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate", help="calibrate initial actuator lengths on the simulated box",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", required=True, metavar="NAME", help=f"box: {', '.join(PRESETS)}")
    parser.add_argument("--inject-errors", required=True, metavar="E1,...,E6",
                        help="true l0 − nominal l0 per actuator X1..Z3, m")
    parser.add_argument("--noise", type=float, default=SensorModel().external_noise_m, metavar="SIGMA",
                        help="σ of the external measurement, m (default %(default)g; 0 allowed)")
    parser.add_argument("--pin-errors", type=float, default=0.0, metavar="SIGMA_M",
                        help="σ of every pin coordinate's error, m (default 0)")
    parser.add_argument("--gain-errors", type=float, default=0.0, metavar="SIGMA",
                        help="σ of every LVDT's relative gain error (default 0)")
    parser.add_argument("--frame-error", default="0,0", metavar="SIGMA_M,SIGMA_RAD",
                        help="σ of the external instrument's frame offset (m) and angles (rad) (default 0,0)")
    parser.add_argument("--bias", type=float, default=0.0, metavar="SIGMA_M",
                        help="σ of the external readings' constant bias, m (default 0)")
    parser.add_argument("--method", default="lengths", metavar="|".join(METHODS),
                        help="lengths: the report's six-length method; full: full kinematic calibration")
    parser.add_argument("--poses", type=int, default=FullCalibrationSettings().poses, metavar="N",
                        help="identification poses of --method full (default %(default)s)")
    parser.add_argument("--verification-poses", type=int, default=12, metavar="N",
                        help="held-out poses of the verification (default %(default)s)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the sensor noise, the box's errors and the poses (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON document (SI units)")
    parser.set_defaults(run=run)


def _errors(text: str) -> tuple[float, ...]:
    items = text.split(",")
    if len(items) != 6:
        raise ValueError(f"--inject-errors: expected 6 numbers (m), got {len(items)}")
    try:
        values = tuple(float(v) for v in items)
    except ValueError:
        raise ValueError(f"--inject-errors: not all numbers: {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"--inject-errors: values must be finite, got {text!r}")
    return values


def _sigma(value: float, flag: str, unit: str) -> float:
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{flag}: σ must be a finite number ≥ 0 ({unit}), got {value!r}")
    return value


def _frame_error(text: str) -> tuple[float, float]:
    items = text.split(",")
    try:
        values = tuple(float(v) for v in items)
    except ValueError:
        raise ValueError(f"--frame-error: expected SIGMA_M,SIGMA_RAD, got {text!r}") from None
    if len(values) != 2:
        raise ValueError(f"--frame-error: expected 2 numbers SIGMA_M,SIGMA_RAD, got {len(values)}")
    return _sigma(values[0], "--frame-error", "m"), _sigma(values[1], "--frame-error", "rad")


# Which flag each field of KinematicErrorModel comes from, for its range errors.
_ERROR_FLAGS = {"pin_sigma_m": "--pin-errors", "lvdt_gain_sigma": "--gain-errors",
                "frame_sigma_m": "--frame-error", "frame_sigma_rad": "--frame-error",
                "external_bias_m": "--bias"}


def _error_model(args) -> KinematicErrorModel:
    frame_m, frame_rad = _frame_error(args.frame_error)
    values = {"pin_sigma_m": _sigma(args.pin_errors, "--pin-errors", "m"),
              "lvdt_gain_sigma": _sigma(args.gain_errors, "--gain-errors", "relative"),
              "frame_sigma_m": frame_m, "frame_sigma_rad": frame_rad,
              "external_bias_m": _sigma(args.bias, "--bias", "m")}
    try:
        return KinematicErrorModel(**values, seed=args.seed)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"{_ERROR_FLAGS[first['loc'][0]]}: {first['msg']}") from None


def _config(args) -> SimulatedBoxConfig:
    preset(args.preset)                                   # unknown preset: a clear GeometryError
    errors = _errors(args.inject_errors)
    _sigma(args.noise, "--noise", "m")
    if args.method not in METHODS:
        raise ValueError(f"--method: expected one of {', '.join(METHODS)}, got {args.method!r}")
    if args.verification_poses < 1:
        raise ValueError(f"--verification-poses: at least 1, got {args.verification_poses}")
    model = _error_model(args)
    try:
        return SimulatedBoxConfig(preset=args.preset, initial_length_errors_m=errors,
                                  sensors=SensorModel(external_noise_m=args.noise),
                                  specimen=SpecimenModel(kind="none"), errors=model, seed=args.seed)
    except ValidationError as exc:
        raise ValueError(f"--inject-errors: {exc.errors()[0]['msg']}") from None


def _full_settings(args) -> FullCalibrationSettings:
    try:
        return FullCalibrationSettings(poses=args.poses, seed=args.seed)
    except ValidationError as exc:
        raise ValueError(f"--poses: {exc.errors()[0]['msg']}") from None


def true_parameters(box: SimulatedBox) -> np.ndarray:
    """The simulated box's θ in the order of ``calibration.full.parameter_names`` (SI).

    The instrument frame includes the readings' bias, which it absorbs (exactly
    in position, to first order in rotation).
    """
    e = box.errors
    return np.concatenate((e.base_pins_m.reshape(-1), e.platform_pins_m.reshape(-1),
                           box.config.initial_length_errors_m, e.lvdt_gains, e.frame + e.bias))


def _lengths_parameters(recovered, injected) -> list[dict]:
    return [{"name": f"initial_length_{n}", "true": float(t), "identified": float(r), "identifiable": True}
            for n, t, r in zip(ACTUATOR_NAMES, injected, recovered)]


def _calibrate_lengths(runner, measure, settings: CalibrationSettings, injected, on_progress=None) -> dict:
    result = calibrate(runner, measure, settings, on_progress)
    return {**result.to_dict(), "recovery_error_m": (result.recovered_errors_m - injected).tolist(),
            "parameters": _lengths_parameters(result.recovered_errors_m, injected)}


def _calibrate_full(runner, measure, settings: FullCalibrationSettings, injected, on_progress=None) -> dict:
    """The full calibration, adopted; today's keys filled with their full-method meaning."""
    nominal = runner.kinematics.geometry
    result = calibrate_full(runner, measure, settings, on_progress)
    adopt_calibration(runner, result)
    recovered = result.identification.theta[36:42]
    reference = compute_sensitivity(nominal, None, runner.kinematics.control_point_m)  # Tables 4.2-4.5
    return {**result.to_dict(), "recovered_errors": recovered.tolist(),
            "calibrated_initial_lengths_m": result.geometry.initial_lengths_m.tolist(),
            "nominal_initial_lengths_m": nominal.initial_lengths_m.tolist(),
            "iterations": result.identification.iterations, "iteration_history": [],
            "paths_m": reference.paths_m.tolist(), "sensitivity": reference.matrices.tolist(),
            "calculated_displacements": reference.displacements.tolist(),
            "rank": reference.rank, "condition_number": reference.condition_number,
            "recovery_error_m": (recovered - injected).tolist(),
            "parameters": result.parameters(true_parameters(runner.daq.daq.box))}


def _phases(args, runner, settings: CalibrationSettings) -> dict[str, int]:
    """The stops each phase is expected to take (the length calibration: its first iteration)."""
    if args.method == "full":
        calibration = args.poses + 1
    else:
        kin = runner.kinematics
        paths = compute_sensitivity(kin.geometry, settings.paths_m, kin.control_point_m).paths_m
        calibration = 2 * len(paths) + 1
    held_out = 2 * args.verification_poses + 1
    return {"verification before": VERIFICATION_STOPS, "held-out poses before": held_out,
            "calibration": calibration, "verification after": VERIFICATION_STOPS, "held-out poses after": held_out}


def compute(args, bar: ProgressBar | None = None) -> dict:
    """Verify, calibrate, verify; the JSON document (SI units).

    ``bar`` counts the stops of every phase. On Ctrl-C (``KeyboardInterrupt``) the
    box is commanded to hold where it is and the interrupt goes on up.
    """
    config = _config(args)
    full_settings = _full_settings(args)
    sensors = config.sensors
    sigma = sensors.external_noise_m
    rotation_sigma = math.sqrt(2.0) * sigma / sensors.external_arm_m     # the DMM's rotation noise
    settings = CalibrationSettings(
        measurement_sigma=(sigma,) * 3 + (rotation_sigma,) * 3 if sigma > 0 else None)
    runner = start_box(config, settings.step)
    try:
        return _measure(args, config, runner, settings, full_settings, bar)
    except KeyboardInterrupt:
        runner.cancel()                   # a move in progress ends: the box holds where it is
        raise


def _measure(args, config: SimulatedBoxConfig, runner, settings: CalibrationSettings,
             full_settings: FullCalibrationSettings, bar: ProgressBar | None) -> dict:
    """The phases of :func:`compute` on the started box; the JSON document."""
    phases = Phases(bar or ProgressBar(None, None), _phases(args, runner, settings))
    box = runner.daq.box
    measure = box.measure_pose_externally
    sigma = config.sensors.external_noise_m

    def true_pose():
        return np.array(box.pose)

    held_out = random_poses(runner.kinematics.geometry, args.verification_poses,
                            np.random.default_rng(args.seed + VERIFICATION_SEED), VERIFICATION_WORKSPACE,
                            VERIFICATION_STROKES, runner.kinematics.control_point_m)
    tell = phases.callback
    before = verify(runner, measure, settings.step, samples=settings.samples,
                    on_progress=tell("verification before"))
    held_before = verify_poses(runner, true_pose, held_out, settings.step, samples=VERIFICATION_SAMPLES,
                               on_progress=tell("held-out poses before"))
    injected = np.array(config.initial_length_errors_m)
    if args.method == "full":
        calibration = _calibrate_full(runner, measure, full_settings, injected, tell("calibration"))
    else:
        calibration = _calibrate_lengths(runner, measure, settings, injected, tell("calibration"))
    after = verify(runner, measure, settings.step, samples=settings.samples, on_progress=tell("verification after"))
    held_after = verify_poses(runner, true_pose, held_out, settings.step, samples=VERIFICATION_SAMPLES,
                              on_progress=tell("held-out poses after"))
    errors = config.errors
    return {
        "preset": args.preset, "specimen": "none", "noise_m": sigma, "seed": args.seed, "method": args.method,
        "units": "SI (m, rad); crosstalk in mm/mm, deg/mm, mm/deg, deg/deg (report Table 4.7)",
        "injected_errors_m": injected.tolist(),
        "unmodelled_errors": {"pin_sigma_m": errors.pin_sigma_m, "lvdt_gain_sigma": errors.lvdt_gain_sigma,
                              "frame_sigma_m": errors.frame_sigma_m, "frame_sigma_rad": errors.frame_sigma_rad,
                              "external_bias_m": errors.external_bias_m},
        **calibration,
        "verification_amplitudes": before.amplitudes.tolist(), "capacity": before.capacity.tolist(),
        "max_error_before": before.max_error.tolist(), "max_error_after": after.max_error.tolist(),
        "max_error_percent_full_stroke_before": before.max_error_percent_full_stroke.tolist(),
        "max_error_percent_full_stroke_after": after.max_error_percent_full_stroke.tolist(),
        "crosstalk_before": before.crosstalk.tolist(), "crosstalk_after": after.crosstalk.tolist(),
        "mean_crosstalk_before": before.mean_crosstalk, "mean_crosstalk_after": after.mean_crosstalk,
        "verification_poses": held_out.tolist(),
        "max_error_percent_full_stroke_verification_before": held_before.max_error_percent_full_stroke.tolist(),
        "max_error_percent_full_stroke_verification": held_after.max_error_percent_full_stroke.tolist(),
    }


def _sensitivity_lines(doc: dict) -> list[str]:
    table = np.array([1e3] * 3 + [180.0 / math.pi] * 3)[:, None]     # SI -> ×10⁻³ mm/mm, deg/mm
    lines = ["sensitivity Su|δl(k) [×10⁻³ mm/mm; rotations ×10⁻³ deg/mm] (report Tables 4.2-4.5)"]
    for k, (path, matrix) in enumerate(zip(doc["paths_m"], doc["sensitivity"]), start=1):
        moved = "  ".join(f"{n} {v * _MM:+.3f}" for n, v in zip(ACTUATOR_NAMES, path) if v)
        lines += [f"path {k}: {moved} mm", "      " + "".join(f"{'ε' + n:>10}" for n in ACTUATOR_NAMES)]
        for name, row in zip(DOF_NAMES, np.array(matrix) * table):
            lines.append(f"  {name:<4}" + "".join(f"{v:10.3f}" for v in row))
    lines.append(f"SU: rank {doc['rank']}, condition number {doc['condition_number']:.1f} (SI units)")
    return lines


def _report(doc: dict) -> str:
    lines = [f"calibration of {doc['preset']} (simulated, no specimen, method {doc['method']}), external "
             f"noise σ {doc['noise_m'] * _MM:.4f} mm, seed {doc['seed']}", ""] + _sensitivity_lines(doc)
    lines += ["", f"{'iteration':>9}{'|εU|':>12}{'noise':>12}" + "".join(
        f"{'ε' + n + ' [mm]':>12}" for n in ACTUATOR_NAMES) + "  applied"]
    for it in doc["iteration_history"]:
        lines.append(f"{it['iteration']:>9}{it['error_norm']:12.3e}{it['noise_norm']:12.3e}"
                     + "".join(f"{v * _MM:12.4f}" for v in it["increment_m"])
                     + f"  {'yes' if it['applied'] else 'no'}")
    lines += ["", f"{'actuator':<9}{'injected [mm]':>15}{'recovered [mm]':>16}{'difference [mm]':>17}"]
    for name, inj, rec in zip(ACTUATOR_NAMES, doc["injected_errors_m"], doc["recovered_errors"]):
        lines.append(f"{name:<9}{inj * _MM:15.4f}{rec * _MM:16.4f}{(rec - inj) * _MM:17.4f}")
    lines += ["", "crosstalk, response per unit input (report Table 4.7 form): after (before)",
              f"{'input':<10}" + "".join(f"{n + ' [' + u + ']':>20}" for n, u in zip(DOF_NAMES, _UNIT))]
    for i, name in enumerate(DOF_NAMES):
        cells = [f"{a:8.4f} ({b:8.4f})"
                 for a, b in zip(doc["crosstalk_after"][i], doc["crosstalk_before"][i])]
        lines.append(f"{name + ' [' + _UNIT[i] + ']':<10}" + "".join(f"{c:>20}" for c in cells))
    lines += ["", "accuracy in the loading direction (report Table 4.8 form; full stroke = 2 × capacity)",
              f"{'axis':<10}{'amplitude':>11}{'max error before':>18}{'after':>10}"
              f"{'% full stroke before':>22}{'after':>9}"]
    for i, name in enumerate(DOF_NAMES):
        unit = DISPLAY_UNITS[i]
        lines.append(f"{name + ' [' + _UNIT[i] + ']':<10}{doc['verification_amplitudes'][i] * unit:11.3f}"
                     f"{doc['max_error_before'][i] * unit:18.4f}{doc['max_error_after'][i] * unit:10.4f}"
                     f"{doc['max_error_percent_full_stroke_before'][i]:22.4f}"
                     f"{doc['max_error_percent_full_stroke_after'][i]:9.4f}")
    before, after = doc["mean_crosstalk_before"], doc["mean_crosstalk_after"]
    reduced = f" (reduced by {100.0 * (1.0 - after / before):.1f} %)" if before > 0 else ""
    lines += ["", f"mean |crosstalk|: before {before:.5f}, after {after:.5f}{reduced}"]
    lines += ["", f"held-out verification: {len(doc['verification_poses'])} combined poses no calibration "
              "used, true pose (% full stroke)", f"{'axis':<10}{'before':>10}{'after':>10}"]
    for i, name in enumerate(DOF_NAMES):
        lines.append(f"{name:<10}{doc['max_error_percent_full_stroke_verification_before'][i]:10.4f}"
                     f"{doc['max_error_percent_full_stroke_verification'][i]:10.4f}")
    if doc["method"] == "full":
        hidden = [p["name"] for p in doc["parameters"] if not p["identifiable"]]
        lines += ["", f"full calibration: {len(doc['identification_poses'])} D-optimal poses, rank "
                  f"{doc['identification_rank']}, condition number "
                  f"{doc['identification_condition_number']:.0f} (scaled columns), residual "
                  f"{doc['residual_rms_m'] * 1e6:.2f} µm rms; null space dimension "
                  f"{doc['null_space_dimension']} ({doc['gauge']}); {len(hidden)} parameters identifiable "
                  "only within that gauge"]
    return "\n".join(lines)


def run(args) -> int:
    # Everything is computed before printing: an error or Ctrl-C leaves stdout empty.
    with progress_bar("calibrate", quiet=args.json) as bar:
        try:
            doc = compute(args, bar)
        except KeyboardInterrupt:
            doc = None
    if doc is None:                       # said once the bar is gone
        of = "" if bar.total is None else f" of {bar.total:.0f}"
        return say_interrupted("calibrate", f"after {bar.completed:.0f}{of} stops; the box holds")
    print(json.dumps(doc, allow_nan=False) if args.json else _report(doc))
    return 0
