"""``lbcb-om calibrate``: external calibration of the initial lengths on the simulated box.

The simulated box (no specimen) gets true initial lengths that differ from the
nominal ones by ``--inject-errors`` (m, X1,X2,Y1,Z1,Z2,Z3); the controller
starts from the nominal geometry. The command verifies the box by single-axis
moves (report §4.4.3), calibrates it with the stroke paths of Table 4.1
(§4.4.1-4.4.2) and verifies again. ``--json`` prints one document in SI units
(crosstalk in the report's mm and degree ratios); the table shows mm and
degrees. A negative first value needs the ``=`` form: ``--inject-errors=-1e-3,...``.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
from pydantic import ValidationError

from control_worker.calibration.procedure import CalibrationSettings, calibrate
from control_worker.calibration.verification import DISPLAY_UNITS, verify
from control_worker.geometry import ACTUATOR_NAMES, DOF_NAMES, PRESETS, preset
from control_worker.scenarios import start_box
from control_worker.simulation.config import SensorModel, SimulatedBoxConfig, SpecimenModel

_MM = 1e3
_UNIT = ("mm",) * 3 + ("deg",) * 3


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "calibrate", help="calibrate initial actuator lengths on the simulated box",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", required=True, metavar="NAME", help=f"box: {', '.join(PRESETS)}")
    parser.add_argument("--inject-errors", required=True, metavar="E1,...,E6",
                        help="true l0 − nominal l0 per actuator X1..Z3, m")
    parser.add_argument("--noise", type=float, default=SensorModel().external_noise_m, metavar="SIGMA",
                        help="σ of the external measurement, m (default %(default)g; 0 allowed)")
    parser.add_argument("--seed", type=int, default=0, help="sensor-noise seed (default 0)")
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


def _config(args) -> SimulatedBoxConfig:
    preset(args.preset)                                   # unknown preset: a clear GeometryError
    errors = _errors(args.inject_errors)
    if not (math.isfinite(args.noise) and args.noise >= 0):
        raise ValueError(f"--noise: σ must be a finite number ≥ 0 (m), got {args.noise!r}")
    try:
        return SimulatedBoxConfig(preset=args.preset, initial_length_errors_m=errors,
                                  sensors=SensorModel(external_noise_m=args.noise),
                                  specimen=SpecimenModel(kind="none"), seed=args.seed)
    except ValidationError as exc:
        raise ValueError(f"--inject-errors: {exc.errors()[0]['msg']}") from None


def compute(args) -> dict:
    """Verify, calibrate, verify; the JSON document (SI units)."""
    config = _config(args)
    sensors = config.sensors
    sigma = sensors.external_noise_m
    rotation_sigma = math.sqrt(2.0) * sigma / sensors.external_arm_m     # the DMM's rotation noise
    settings = CalibrationSettings(
        measurement_sigma=(sigma,) * 3 + (rotation_sigma,) * 3 if sigma > 0 else None)
    runner = start_box(config, settings.step)
    measure = runner.daq.box.measure_pose_externally
    before = verify(runner, measure, settings.step, samples=settings.samples)
    result = calibrate(runner, measure, settings)
    after = verify(runner, measure, settings.step, samples=settings.samples)
    injected = np.array(config.initial_length_errors_m)
    return {
        "preset": args.preset, "specimen": "none", "noise_m": sigma, "seed": args.seed,
        "units": "SI (m, rad); crosstalk in mm/mm, deg/mm, mm/deg, deg/deg (report Table 4.7)",
        "injected_errors_m": injected.tolist(), **result.to_dict(),
        "recovery_error_m": (result.recovered_errors_m - injected).tolist(),
        "verification_amplitudes": before.amplitudes.tolist(), "capacity": before.capacity.tolist(),
        "max_error_before": before.max_error.tolist(), "max_error_after": after.max_error.tolist(),
        "max_error_percent_full_stroke_before": before.max_error_percent_full_stroke.tolist(),
        "max_error_percent_full_stroke_after": after.max_error_percent_full_stroke.tolist(),
        "crosstalk_before": before.crosstalk.tolist(), "crosstalk_after": after.crosstalk.tolist(),
        "mean_crosstalk_before": before.mean_crosstalk, "mean_crosstalk_after": after.mean_crosstalk,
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
    lines = [f"calibration of {doc['preset']} (simulated, no specimen), external noise σ "
             f"{doc['noise_m'] * _MM:.4f} mm, seed {doc['seed']}", ""] + _sensitivity_lines(doc)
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
    return "\n".join(lines)


def run(args) -> int:
    # Everything is computed before printing: an error leaves stdout empty.
    doc = compute(args)
    print(json.dumps(doc, allow_nan=False) if args.json else _report(doc))
    return 0
