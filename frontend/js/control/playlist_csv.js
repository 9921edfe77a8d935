// Step-wise playlists as CSV: a header naming x, y, z, rx, ry, rz (any order) and
// optionally load_axes (DOF names separated by spaces or ';'), one target per row,
// in the user's units: displacements for the displacement axes, loads for the load axes.

import { DOF_NAMES } from "./quantities.js";

export const EXAMPLE_CSV = "x,y,z,rx,ry,rz,load_axes\n1,0,0,0,0,0,\n2,0,0,0,0,0,\n0,0,0,0,0,0,\n";

/**
 * Parse ``text`` into ``{items: [{target (SI), load_axes}], rows: [[user values]], loadAxes: [[names]]}``;
 * throws an Error naming the line of the first problem.
 */
export function parsePlaylist(text, units) {
  const lines = text.split(/\r?\n/).map((line, k) => ({ line: line.trim(), number: k + 1 }))
    .filter(({ line }) => line && !line.startsWith("#"));
  if (!lines.length) throw new Error("the playlist is empty: a header line and one row per target");
  const header = lines[0].line.split(",").map((name) => name.trim().toLowerCase());
  const missing = DOF_NAMES.filter((name) => !header.includes(name));
  if (missing.length) throw new Error(`line ${lines[0].number}: the header needs ${missing.join(", ")}`);
  const unknown = header.filter((name) => name && !DOF_NAMES.includes(name) && name !== "load_axes");
  if (unknown.length) throw new Error(`line ${lines[0].number}: unknown column ${unknown.join(", ")}`);
  const loadColumn = header.indexOf("load_axes");
  const body = lines.slice(1);
  if (!body.length) throw new Error("the playlist has a header but no target");
  if (body.length > 10000) throw new Error("at most 10,000 targets");
  const items = [];
  const rows = [];
  const loadAxes = [];
  for (const { line, number } of body) {
    const cells = line.split(",").map((cell) => cell.trim());
    if (cells.length > header.length) {
      throw new Error(`line ${number}: ${cells.length} cells, the header has ${header.length}`);
    }
    const axes = loadColumn >= 0 && cells[loadColumn] ? cells[loadColumn].split(/[\s;|]+/).filter(Boolean) : [];
    const bad = axes.filter((name) => !DOF_NAMES.includes(name));
    if (bad.length) throw new Error(`line ${number}: unknown load axis ${bad.join(", ")}; use ${DOF_NAMES.join(", ")}`);
    const values = DOF_NAMES.map((name) => {
      const cell = cells[header.indexOf(name)];
      const value = Number(cell);
      if (cell === undefined || cell === "" || !Number.isFinite(value)) {
        throw new Error(`line ${number}: ${name} is not a number`);
      }
      return value;
    });
    const target = values.map((value, i) =>
      units.toSI(axes.includes(DOF_NAMES[i]) ? units.loadKind(i) : units.poseKind(i), value));
    items.push({ target, load_axes: axes });
    rows.push(values);
    loadAxes.push(axes);
  }
  return { items, rows, loadAxes };
}
