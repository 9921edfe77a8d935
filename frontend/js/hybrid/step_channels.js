// What a hybrid run's step records (backend/hybrid/coordinator.py StepRecord) offer to plot:
// groups of channels built from the run's model document, one RollingStore column per
// channel, and the conversion of a step record into a store row. Everything is SI.
//
// Global DOFs have names only (model.dofs); a name whose last part is rx / ry / rz, or starts
// with "rot" or "theta", is a rotation (rad, its restoring force a moment, N·m), any other
// a translation (m, N). A substructure's record holds six local DOFs at its control point
// in the box's order [x, y, z, rx, ry, rz]: target, measured pose and loads; on a DOF its
// mapping holds in load control (mapping.held_loads) the target is that load.

import { DOFS, LOAD_KINDS, LOADS, POSE_KINDS } from "../charts/channels.js";

const ROTATION_NAME = /(^|[-_.:/\s])(r[xyz]|rot\w*|theta\w*|θ\w*)$/i;

/** The quantity of global DOF `name`: "angle" for a rotation, else "length". */
export function dofKind(name) {
  return ROTATION_NAME.test(name) ? "angle" : "length";
}

const forceKindOf = (kind) => (kind === "angle" ? "moment" : "force");
const six = (values, i) => (Array.isArray(values) ? values[i] : NaN);

/**
 * The channel groups of a run.
 * @param {{dofs: string[], substructures?: Array<{name: string, kind: string, mapping?: object}>}} model the
 *   run's model document (GET /api/hybrid/runs/{id}/model)
 * @returns {Array<{id: string, label: string, short: string, substructure: string|null,
 *   experimental: boolean, field: string, names: string[], kinds: string[],
 *   values: (record: object) => number[]}>}
 */
export function channelGroups(model) {
  const dofs = model.dofs || [];
  const kinds = dofs.map(dofKind);
  const groups = [
    { id: "g.d", label: "Global displacement", short: "displacement", substructure: null, experimental: false,
      field: "displacement", names: dofs, kinds, values: (r) => dofs.map((_, i) => six(r.displacement, i)) },
    { id: "g.r", label: "Global restoring force", short: "restoring force", substructure: null,
      experimental: false, field: "restoring_force", names: dofs, kinds: kinds.map(forceKindOf),
      values: (r) => dofs.map((_, i) => six(r.restoring_force, i)) },
  ];
  if (model.continuous) {
    // A continuous run's error indicators (backend/hybrid/continuous.py), one value per step.
    const indicator = (key) => (r) => (Number.isFinite(r.indicators?.[key]) ? r.indicators[key] : NaN);
    const keys = ["tracking_error_m", "load_error_ratio", "energy_error_ratio"];
    groups.push({ id: "g.i", label: "Error indicators", short: "indicator", substructure: null,
      experimental: false, field: "indicators", indicators: true,
      names: ["tracking error", "held load error", "energy error"], kinds: ["length", "ratio", "ratio"],
      values: (r) => keys.map((key) => indicator(key)(r)) });
  }
  (model.substructures || []).forEach((sub, k) => {
    const local = (field) => (r) => DOFS.map((_, i) => six(r.substructures?.[sub.name]?.[field], i));
    const measured = local("measured");
    const loads = local("loads");
    const target = local("target");
    // A DOF held in load control has its load as the target (§8.3.3), and its control error is in load.
    const held = DOFS.map((name) => Object.hasOwn(sub.mapping?.held_loads || {}, name));
    const targetNames = DOFS.map((name, i) => (held[i] ? `${LOADS[i]} (held)` : name));
    const targetKinds = DOFS.map((_, i) => (held[i] ? LOAD_KINDS[i] : POSE_KINDS[i]));
    const base = { substructure: sub.name, experimental: sub.kind === "experimental" };
    const tag = `${sub.name} (${sub.kind})`;
    groups.push(
      { ...base, id: `s${k}.m`, label: `${tag}: measured`, short: `${sub.name} measured`, field: "measured",
        names: DOFS, kinds: POSE_KINDS, values: measured },
      { ...base, id: `s${k}.t`, label: `${tag}: target`, short: `${sub.name} target`, field: "target",
        names: targetNames, kinds: targetKinds, values: target },
      { ...base, id: `s${k}.e`, label: `${tag}: control error (target − measured)`, short: `${sub.name} error`,
        field: "error", names: targetNames, kinds: targetKinds,
        values: (r) => {
          const reached = measured(r);
          const carried = loads(r);
          return target(r).map((t, i) => t - (held[i] ? carried[i] : reached[i]));
        } },
      { ...base, id: `s${k}.f`, label: `${tag}: loads`, short: `${sub.name} loads`, field: "loads",
        names: LOADS, kinds: LOAD_KINDS, values: loads });
  });
  return groups;
}

/** Store column of element `i` of `group`. */
export const columnOf = (group, i) => `${group.id}.${i}`;

/** Every channel of `groups`: {column, label, short (for an axis), kind, group, index}. */
export function channelsOf(groups) {
  return groups.flatMap((g) => g.names.map((name, i) => ({
    column: columnOf(g, i), label: `${g.label}: ${name}`, short: `${g.short} ${name}`, kind: g.kinds[i],
    group: g, index: i,
  })));
}

/** The store's columns: "time" (model time, s) first, then every channel. */
export function storeColumns(groups) {
  return ["time", ...channelsOf(groups).map((c) => c.column)];
}

/** A store row from one step record, in the order of storeColumns(groups). */
export function stepRow(groups, record) {
  const row = [record.time_s];
  for (const group of groups) row.push(...group.values(record));
  return row;
}
