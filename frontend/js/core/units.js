// Display units per user (stored in this browser): lab units mm / deg / kN / kN·m by
// default, SI (m / rad / N / N·m) on request. Values travel in SI; these convert for
// display and back (toSI) for what the user types.

const STORAGE_KEY = "lbcb-om.units";
export const SYSTEMS = {
  lab: {
    length: { unit: "mm", perSI: 1e3 },
    angle: { unit: "deg", perSI: 180 / Math.PI },
    force: { unit: "kN", perSI: 1e-3 },
    moment: { unit: "kN·m", perSI: 1e-3 },
    ratio: { unit: "%", perSI: 100 },
  },
  si: {
    length: { unit: "m", perSI: 1 },
    angle: { unit: "rad", perSI: 1 },
    force: { unit: "N", perSI: 1 },
    moment: { unit: "N·m", perSI: 1 },
    ratio: { unit: "%", perSI: 100 },
  },
};
const listeners = new Set();

function stored() {
  try {
    const value = localStorage.getItem(STORAGE_KEY);
    return value in SYSTEMS ? value : "lab";
  } catch {
    return "lab";
  }
}

function factor(kind) {
  const entry = SYSTEMS[units.system][kind];
  if (!entry) throw new Error(`unknown kind of quantity ${kind}: use length, angle, force, moment or ratio`);
  return entry.perSI;
}

export const units = {
  /** "lab" (mm, deg, kN) or "si". */
  system: stored(),
  /** Choose the system ("lab" | "si"), remember it, tell the listeners. */
  set(system) {
    if (!(system in SYSTEMS)) throw new Error(`unknown unit system ${system}`);
    units.system = system;
    try { localStorage.setItem(STORAGE_KEY, system); } catch { /* private mode: this page only */ }
    listeners.forEach((cb) => cb(system));
  },
  /** `callback(system)` on every change; returns an unsubscribe function. */
  onChange(callback) {
    listeners.add(callback);
    return () => listeners.delete(callback);
  },
  length: (m) => m * factor("length"),
  angle: (rad) => rad * factor("angle"),
  force: (n) => n * factor("force"),
  moment: (nm) => nm * factor("moment"),
  /** A display value of `kind` from SI. */
  fromSI: (kind, value) => value * factor(kind),
  /** The SI value of a display value of `kind`. */
  toSI: (kind, value) => value / factor(kind),
  /** The unit shown for `kind`, e.g. "mm". */
  label: (kind) => SYSTEMS[units.system][kind].unit,
  /** The kind of DOF `i` of a pose (x, y, z: length; rx, ry, rz: angle). */
  poseKind: (i) => (i < 3 ? "length" : "angle"),
  /** The kind of DOF `i` of a Cartesian load (fx, fy, fz: force; mx, my, mz: moment). */
  loadKind: (i) => (i < 3 ? "force" : "moment"),
  /** `si` shown in `kind`'s display unit with `digits` decimals, and the unit. */
  format(kind, si, digits = 3) {
    if (typeof si !== "number" || !Number.isFinite(si)) return "–";
    return `${units.fromSI(kind, si).toFixed(digits)} ${units.label(kind)}`;
  },
};
