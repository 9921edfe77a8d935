// The monitored channels: which telemetry signal each comes from, its element names, the
// kind of quantity of each element (for units.js), and the conversion of telemetry
// messages (backend/runtime/telemetry.py) into RollingStore rows. Everything is SI.

export const ACTUATORS = ["X1", "X2", "Y1", "Z1", "Z2", "Z3"];
export const DOFS = ["x", "y", "z", "rx", "ry", "rz"];
export const LOADS = ["Fx", "Fy", "Fz", "Mx", "My", "Mz"];
/** Quantity of each element of a pose (x..rz) and of a load (Fx..Mz), for units.js. */
export const POSE_KINDS = ["length", "length", "length", "angle", "angle", "angle"];
export const LOAD_KINDS = ["force", "force", "force", "moment", "moment", "moment"];
const six = (kind) => Array(6).fill(kind);

/** Worker phases by code (control_worker/worker/shared_state.py PHASES). */
export const PHASES = ["idle", "balancing", "ramp", "converge", "hold", "mixed-iteration",
  "function-generator", "fault", "e-stop", "stopped", "watchdog-hold", "continuous"];
/** Limit kinds by bit of `limit_state` (control_worker/limits.py LimitKind order). */
export const LIMIT_KINDS = ["actuator-stroke", "actuator-force", "cartesian-displacement", "cartesian-load",
  "command-increment", "following-error", "sensor", "kinematics", "actuator-command"];

/**
 * One six-element signal shown as a group of channels.
 * `space` is "actuator" or "cartesian"; `kinds[i]` the quantity of element i; `short` names
 * an actuator group on a chart axis.
 */
export const GROUPS = [
  { signal: "stroke", short: "stroke", label: "Stroke (measured)", space: "actuator", names: ACTUATORS,
    kinds: six("length") },
  { signal: "actuator_command", short: "command", label: "Actuator command", space: "actuator", names: ACTUATORS,
    kinds: six("length") },
  { signal: "servo_error", short: "servo error", label: "Servo error (command − stroke)", space: "actuator",
    names: ACTUATORS, kinds: six("length") },
  { signal: "force", short: "force", label: "Actuator force", space: "actuator", names: ACTUATORS,
    kinds: six("force") },
  { signal: "measured_displacement", label: "Displacement (measured)", space: "cartesian", names: DOFS,
    kinds: POSE_KINDS },
  { signal: "cartesian_command", label: "Displacement (command)", space: "cartesian", names: DOFS, kinds: POSE_KINDS },
  { signal: "measured_load", label: "Load (measured)", space: "cartesian", names: LOADS, kinds: LOAD_KINDS },
];

/** Store column of element `i` of `group`, e.g. "stroke.X1". */
export const columnOf = (group, i) => `${group.signal}.${group.names[i]}`;

/** Every store column: "time" first, then each group's six. */
export const STORE_COLUMNS = ["time", ...GROUPS.flatMap((g) => g.names.map((_, i) => columnOf(g, i)))];

/** Every plottable channel: {column, label, kind}, e.g. for the X–Y selectors. */
export const CHANNELS = GROUPS.flatMap((g) => g.names.map((name, i) => ({
  column: columnOf(g, i), label: `${g.label}: ${name}`, kind: g.kinds[i], group: g, index: i,
})));
export const channelByColumn = new Map(CHANNELS.map((c) => [c.column, c]));

/** The telemetry signals the monitor subscribes to. */
export const MONITOR_SIGNALS = ["time", "phase", ...GROUPS.map((g) => g.signal), "stiffness", "limit_state",
  "pressure_state"];

/** A store row from one `sample` message's values. */
export function sampleRow(values) {
  const row = [values.time];
  for (const group of GROUPS) {
    const v = values[group.signal];
    for (let i = 0; i < 6; i++) row.push(Array.isArray(v) ? v[i] : NaN);
  }
  return row;
}

/**
 * Store rows from a `history` message's values (the sample ring's signals; the ring
 * has no servo error, so it is the command minus the stroke of the same sample).
 */
export function historyRows(values) {
  const times = values.time || [];
  const derived = { ...values };
  if (!derived.servo_error && values.actuator_command && values.stroke) {
    derived.servo_error = values.actuator_command.map((command, k) =>
      command.map((c, i) => c - values.stroke[k][i]));
  }
  return times.map((t, k) => {
    const row = { time: t };
    for (const group of GROUPS) row[group.signal] = derived[group.signal] ? derived[group.signal][k] : null;
    return sampleRow(row);
  });
}

/** A function SI → the user's display units for quantity `kind` (units.js). */
export function toDisplay(units, kind) {
  return (si) => units[kind](si);
}
