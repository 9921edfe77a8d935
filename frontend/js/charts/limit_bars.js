// Limit usage: for every banded channel (strokes, actuator forces, Cartesian displacement
// and loads) the reading as a fraction of the bound on its side (value / upper bound when
// positive, value / lower bound when negative), from the limits in force
// (GET /api/settings/limits), and the limit kinds latched now (`limit_state` bits).

import { clear, h } from "../core/dom.js";
import { ACTUATORS, DOFS, LIMIT_KINDS, LOADS } from "./channels.js";

const BANDS = [
  { band: "stroke", signal: "stroke", label: "Strokes", names: ACTUATORS },
  { band: "force", signal: "force", label: "Actuator forces", names: ACTUATORS },
  { band: "displacement", signal: "measured_displacement", label: "Displacement", names: DOFS },
  { band: "load", signal: "measured_load", label: "Loads", names: LOADS },
];
const WARN = 0.8;
const DANGER = 0.95;

/**
 * Fraction of the band a reading uses: 0 at zero, 1 on the bound of its side, above 1
 * beyond it. A band that does not contain zero measures from its centre.
 */
export function usage(value, lower, upper) {
  if (lower < 0 && upper > 0) return value >= 0 ? value / upper : value / lower;
  const centre = (lower + upper) / 2;
  return Math.abs(value - centre) / ((upper - lower) / 2);
}

export class LimitBars {
  constructor(root) {
    this.root = root;
    this.limits = null;
    this.values = {};
    this.bits = 0;
    this.bars = new Map();
    this.latched = h("p", { class: "limit-latched", "aria-live": "polite" }, "");
    root.append(this.latched);
    this.grid = h("div", { class: "limit-groups" });
    root.append(this.grid);
    this.build();
  }

  build() {
    clear(this.grid);
    for (const group of BANDS) {
      const rows = group.names.map((name, i) => {
        const fill = h("span", { class: "bar-fill" });
        const text = h("span", { class: "bar-text num" }, "–");
        this.bars.set(`${group.band}.${i}`, { fill, text });
        return h("div", { class: "bar-row" }, h("span", { class: "bar-name" }, name),
          h("span", { class: "bar", role: "meter", "aria-label": `${group.label} ${name}`,
            "aria-valuemin": "0", "aria-valuemax": "100" }, fill), text);
      });
      this.grid.append(h("div", { class: "limit-group", dataset: { band: group.band } },
        h("h4", null, group.label), ...rows));
    }
  }

  setLimits(limits) {
    this.limits = limits;
  }

  /** The latest sample's values (SI) and limit_state bits. */
  set(values, bits) {
    this.values = values;
    this.bits = bits;
  }

  render() {
    for (const group of BANDS) {
      const band = this.limits?.[group.band];
      const readings = this.values[group.signal];
      group.names.forEach((_, i) => {
        const { fill, text } = this.bars.get(`${group.band}.${i}`);
        if (!band || !Array.isArray(readings) || !Number.isFinite(readings[i])) {
          text.textContent = "–";
          fill.style.width = "0%";
          return;
        }
        const u = usage(readings[i], band.lower[i], band.upper[i]);
        fill.style.width = `${Math.min(100, 100 * u).toFixed(1)}%`;
        fill.className = `bar-fill${u >= DANGER ? " danger" : u >= WARN ? " warn" : ""}`;
        fill.parentElement.setAttribute("aria-valuenow", (100 * u).toFixed(0));
        text.textContent = `${(100 * u).toFixed(0)} %`;
      });
    }
    const kinds = LIMIT_KINDS.filter((_, bit) => this.bits & (1 << bit));
    this.latched.textContent = kinds.length ? `Latched: ${kinds.join(", ")}` : "No limit latched";
    this.latched.classList.toggle("danger", kinds.length > 0);
  }
}
