// The stiffness Jacobian K the mixed-mode controller uses now (`stiffness` signal, 6×6:
// rows loads Fx..Mz, columns displacements x..rz; Broyden-updated after every ramp,
// Eq. 5.9), each block in the user's units (e.g. kN/mm, kN·m/deg).

import { h } from "../core/dom.js";
import { DOFS, LOAD_KINDS, LOADS, POSE_KINDS } from "./channels.js";
import { formatNumber } from "./readouts.js";

const ROW_KINDS = LOAD_KINDS;       // rows: loads
const COLUMN_KINDS = POSE_KINDS;    // columns: displacements

export class StiffnessTable {
  /** ``note``: what the matrix is, after its units (default: the mixed-mode controller's). */
  constructor(root, units, note = "the mixed-mode controller's, updated after every ramp (Eq. 5.9)") {
    this.root = root;
    this.units = units;
    this.note = note;
    this.matrix = null;
    this.changed = false;
    this.cells = [];
    const head = h("tr", null, h("th", { scope: "col" }, "K"), ...DOFS.map((d) => h("th", { scope: "col" }, d)));
    const rows = LOADS.map((load, r) => {
      const cells = DOFS.map(() => h("td", { class: "num live-value" }, "–"));
      this.cells.push(cells);
      return h("tr", null, h("th", { scope: "row" }, load), ...cells);
    });
    this.unitNote = h("p", { class: "muted" }, "");
    root.append(h("table", { class: "stiffness" }, h("thead", null, head), h("tbody", null, ...rows)), this.unitNote);
  }

  set(matrix) {
    if (Array.isArray(matrix) && matrix.length === 6) {
      this.matrix = matrix;
      this.changed = true;
    }
  }

  /** Element (r, c) in display units: SI × (display per SI of the row) / (display per SI of the column). */
  factor(r, c) {
    return this.units[ROW_KINDS[r]](1) / this.units[COLUMN_KINDS[c]](1);
  }

  render() {
    const u = this.units;
    const [f, m, l, a] = ["force", "moment", "length", "angle"].map((kind) => u.label(kind));
    this.unitNote.textContent = `rows Fx–Fz in ${f}/${l} and ${f}/${a}, rows Mx–Mz in ${m}/${l} and ${m}/${a}; ${this.note}`;
    if (!this.changed) return;
    this.changed = false;
    this.matrix.forEach((row, r) => row.forEach((v, c) => {
      this.cells[r][c].textContent = formatNumber(v * this.factor(r, c));
    }));
  }
}
