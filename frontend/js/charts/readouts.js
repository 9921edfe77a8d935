// Numeric readouts: the latest value of every channel with its min, max and peak (largest
// magnitude) since the last reset, in the user's units. Extremes are tracked on every
// sample (SI); the table is rewritten only when render() is called (a few times a second).

import { h } from "../core/dom.js";
import { GROUPS, columnOf } from "./channels.js";

export class Readouts {
  /**
   * @param {HTMLElement} root
   * @param {object} units core/units.js
   * @param {object[]} [groups] channel groups shown (default: all)
   */
  constructor(root, units, groups = GROUPS) {
    this.root = root;
    this.units = units;
    this.groups = groups;
    this.latest = new Map();
    this.extremes = new Map();
    this.cells = new Map();
    this.changed = true;
    this.labelled = null;           // the unit system the labels show
    this.build();
  }

  build() {
    const body = h("tbody", null);
    for (const group of this.groups) {
      body.append(h("tr", { class: "readout-group" }, h("th", { colspan: 5, scope: "colgroup" }, group.label)));
      group.names.forEach((name, i) => {
        const column = columnOf(group, i);
        const cells = ["value", "min", "max", "peak"].map((what) =>
          h("td", { class: "num live-value", dataset: { readout: `${column}.${what}` } }, "–"));
        const unit = h("span", { class: "unit" }, "");
        this.cells.set(column, { cells, unit, kind: group.kinds[i] });
        body.append(h("tr", null, h("th", { scope: "row" }, name, " ", unit), ...cells));
      });
    }
    const head = h("thead", null, h("tr", null, ...["channel", "value", "min", "max", "peak |·|"].map((t) =>
      h("th", { scope: "col" }, t))));
    this.root.append(h("table", { class: "readouts" }, head, body));
  }

  /** Record one sample's values, {column: SI value}. */
  add(column, value) {
    if (typeof value !== "number" || !Number.isFinite(value)) return;
    this.latest.set(column, value);
    const e = this.extremes.get(column);
    if (e === undefined) this.extremes.set(column, { min: value, max: value, peak: Math.abs(value) });
    else {
      if (value < e.min) e.min = value;
      if (value > e.max) e.max = value;
      if (Math.abs(value) > e.peak) e.peak = Math.abs(value);
    }
    this.changed = true;
  }

  /** Forget every value and extreme (the time base started again: a restart). */
  forget() {
    this.latest.clear();
    this.extremes.clear();
    this.changed = true;
  }

  /** Forget the extremes: min, max and peak start again from the next sample. */
  reset() {
    this.extremes.clear();
    for (const [column, value] of this.latest) this.add(column, value);
    this.changed = true;
  }

  render() {
    if (!this.changed) return;
    this.changed = false;
    const relabel = this.labelled !== this.units.system;
    this.labelled = this.units.system;
    for (const [column, { cells, unit, kind }] of this.cells) {
      const convert = this.units[kind];
      if (relabel) unit.textContent = `(${this.units.label(kind)})`;
      const e = this.extremes.get(column);
      const values = [this.latest.get(column), e?.min, e?.max, e?.peak];
      values.forEach((v, i) => {
        cells[i].textContent = v === undefined ? "–" : formatNumber(convert(v));
      });
    }
  }
}

/** About four significant digits in fixed notation (at most 6 decimals); exponents for
 * magnitudes below 1e-4 or from 1e7. */
export function formatNumber(v) {
  if (!Number.isFinite(v)) return "–";
  const a = Math.abs(v);
  if (a === 0) return "0";
  if (a < 1e-4 || a >= 1e7) return v.toExponential(2);
  return v.toFixed(Math.min(6, Math.max(0, 3 - Math.floor(Math.log10(a)))));
}
