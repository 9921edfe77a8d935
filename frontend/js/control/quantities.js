// DOFs and actuators by name, and reading and showing numbers in the user's units
// (core/units.js converts; SI inside: m, rad, N, N·m).

export const DOF_NAMES = ["x", "y", "z", "rx", "ry", "rz"];
export const DOF_LABELS = ["x", "y", "z", "θx", "θy", "θz"];
export const ACTUATOR_NAMES = ["X1", "X2", "Y1", "Z1", "Z2", "Z3"];
export const LOAD_LABELS = ["Fx", "Fy", "Fz", "Mx", "My", "Mz"];

/** A number for display: up to ``digits`` decimals, no trailing noise. */
export function show(value, digits = 3) {
  if (value === null || value === undefined || !Number.isFinite(Number(value))) return "–";
  const text = Number(value).toFixed(digits);
  return /^-[0.]+$/.test(text) ? text.slice(1) : text;      // no "-0.000" for a value that rounds to zero
}

// Decimals shown per display unit: about a micrometre, a microradian, a newton.
const DECIMALS = { mm: 3, deg: 4, kN: 3, "kN·m": 3, m: 6, rad: 6, N: 1, "N·m": 1 };

/** ``si`` (of ``kind``) as a number in the user's unit, with that unit's decimals (+ ``extra``). */
export function inUnits(units, kind, si, extra = 0) {
  return show(units.fromSI(kind, si), (DECIMALS[units.label(kind)] ?? 3) + extra);
}

/**
 * The number typed in ``input`` as SI of ``kind``; throws an Error naming ``what``
 * when it is empty or not a finite number.
 */
export function readSI(units, kind, input, what) {
  const text = String(input.value).trim();
  const value = Number(text);
  if (text === "" || !Number.isFinite(value)) {
    throw new Error(`${what}: enter a number (${units.label(kind)})`);
  }
  return units.toSI(kind, value);
}

/** A plain finite number typed in ``input``; throws an Error naming ``what``. */
export function readNumber(input, what, { min = -Infinity, max = Infinity } = {}) {
  const text = String(input.value).trim();
  const value = Number(text);
  if (text === "" || !Number.isFinite(value)) throw new Error(`${what}: enter a number`);
  if (value < min || value > max) throw new Error(`${what}: between ${min} and ${max}`);
  return value;
}
