// The calibration's result as the report lays it out (§4.4): the sensitivity
// matrices per stroke path (Tables 4.2-4.5), the errors per iteration (Table 4.6),
// the initial lengths before and after (Eq. 4.19), and the verification's
// crosstalk and accuracy before and after (Tables 4.7-4.8).

import { h } from "../core/dom.js";
import { ACTUATOR_NAMES, DOF_LABELS, inUnits, show } from "./quantities.js";

function table(caption, head, rows, testid) {
  return h("div", { class: "ctl-scroll" }, h("table", { class: "ctl-table ctl-cal-table", "data-testid": testid },
    h("caption", {}, caption),
    h("thead", {}, h("tr", {}, ...head.map((cell) => h("th", { scope: "col" }, cell)))),
    h("tbody", {}, ...rows.map(([label, ...cells]) => h("tr", {}, h("th", { scope: "row" }, label),
      ...cells.map((cell) => h("td", {}, cell)))))));
}

/** Initial lengths before and after, and their change εl (user length unit). */
export function lengthsTable(result, units) {
  const unit = units.label("length");
  const before = result.initial_lengths_before_m;
  const after = result.initial_lengths_after_m;
  return table(`Initial actuator lengths (${unit})`, ["Actuator", "Before", "After", "εl = after − before"],
    ACTUATOR_NAMES.map((name, j) => [name, inUnits(units, "length", before[j]),
      after ? inUnits(units, "length", after[j]) : "–",
      after ? inUnits(units, "length", after[j] - before[j]) : "–"]),
    "ctl-cal-lengths");
}

/** Tables 4.2-4.5: SU|δl(k) × 10⁻³ per path (user length per length, angle per length). */
export function sensitivityTables(result, units) {
  const perLength = units.length(1);
  return result.sensitivity.map((matrix, k) => table(
    `Table 4.${k + 2}: sensitivity matrix SU|δl(${k + 1}) × 10⁻³ `
      + `(${units.label("length")}/${units.label("length")} `
      + `or ${units.label("angle")}/${units.label("length")})`,
    ["u", ...ACTUATOR_NAMES.map((name) => `ε${name}`)],
    matrix.map((row, i) => [DOF_LABELS[i], ...row.map((v) =>
      show(1e3 * units.fromSI(units.poseKind(i), v) / perLength, 3))]),
    `ctl-cal-sensitivity-${k + 1}`));
}

/**
 * Table 4.6: εu|δl(k) per DOF and path, every iteration in one cell (iteration 1 → last),
 * and εl per actuator and iteration.
 */
export function errorTables(result, units) {
  const history = result.iteration_history || [];
  const iterations = history.map((it) => `Iteration ${it.iteration}${it.applied ? "" : " (not applied)"}`);
  const errors = table(`Table 4.6: errors εu|δl(k) per path, iteration 1 → ${history.length} `
    + `(${units.label("length")} or ${units.label("angle")}); |εU| ${show(result.error_norm_before, 6)} → `
    + `${show(result.error_norm_after, 6)} (SI)`,
  ["u", ...result.paths_m.map((_, k) => `δl(${k + 1})`)],
  DOF_LABELS.map((label, i) => [label, ...result.paths_m.map((_, k) => history
    .map((it) => inUnits(units, units.poseKind(i), it.cartesian_errors[k][i], 1)).join(" → "))]),
  "ctl-cal-errors");
  const increments = table(`Table 4.6: εl per iteration (${units.label("length")})`, ["Actuator", ...iterations],
    ACTUATOR_NAMES.map((name, j) => [`εl ${name}`,
      ...history.map((it) => inUnits(units, "length", it.increment_m[j], 1))]),
    "ctl-cal-increments");
  return [errors, increments];
}

/** The stops of an imported calibration: the strokes where the instrument must read. */
export function stopsTable(result, units) {
  return table(`Stops awaiting the instrument's readings (strokes, ${units.label("length")})`,
    ["Stop", "Path", ...ACTUATOR_NAMES],
    result.stops.map((stop) => [String(stop.stop), stop.path === null ? "zero" : String(stop.path + 1),
      ...stop.strokes_m.map((v) => inUnits(units, "length", v))]), "ctl-cal-stops");
}

/** Table 4.7: crosstalk per input axis (rows) in each measured axis, "after (before)", the report's ratios. */
export function crosstalkTable(verification) {
  const { before, after, mean_before: meanBefore, mean_after: meanAfter } = verification.table_4_7_crosstalk;
  const cell = (calibrated, original) => [show(calibrated, 4), h("br"), `(${show(original, 4)})`];
  const rows = DOF_LABELS.map((label, i) => [label, ...DOF_LABELS.map((_, j) => (i === j ? "–"
    : cell(after[i][j], before[i][j])))]);
  rows.push(["mean", cell(meanAfter, meanBefore), "", "", "", "", ""]);
  return table("Table 4.7: crosstalk, calibrated (original), mm/mm, °/mm, mm/° or °/°",
    ["Input \\ measured", ...DOF_LABELS], rows, "ctl-cal-crosstalk");
}

/** Table 4.8: the largest error in the loading direction and as % of the full stroke, after (before). */
export function accuracyTable(verification, units) {
  const a = verification.table_4_8_accuracy;
  return table("Table 4.8: accuracy in the loading direction, calibrated (original)",
    ["Axis", "Amplitude", "Maximum error", "% of full stroke"],
    DOF_LABELS.map((label, i) => {
      const kind = units.poseKind(i);
      return [label, units.format(kind, a.amplitudes[i], 2),
        `${inUnits(units, kind, a.max_error_after[i], 1)} ${units.label(kind)} `
          + `(${inUnits(units, kind, a.max_error_before[i], 1)})`,
        `${show(a.percent_full_stroke_after[i], 2)} (${show(a.percent_full_stroke_before[i], 2)})`];
    }), "ctl-cal-accuracy");
}

/** The full method's identified parameters (SI), with the simulation's truth when known. */
export function parametersTable(result) {
  const truth = result.parameters.some((p) => "true" in p);
  return table(`Identified parameters (rank ${result.identification_rank}, condition number `
    + `${show(result.identification_condition_number, 1)}, residual RMS ${show(result.residual_rms_m * 1e6, 2)} µm)`,
  ["Parameter", "Identified (SI)", "Identifiable", ...(truth ? ["True (simulation)"] : [])],
  result.parameters.map((p) => [p.name, p.identified.toExponential(3), p.identifiable ? "yes" : "no",
    ...(truth ? [p.true === undefined ? "–" : p.true.toExponential(3)] : [])]), "ctl-cal-parameters");
}
