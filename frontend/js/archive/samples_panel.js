// The archive's continuous data (the worker's sample ring, archived at archive_rate_hz with
// the open run: backend/runtime/archive.py): one signal group over a time window — the
// whole run, a step's window or a function's or playlist's — decimated by the API
// (GET /api/runs/{id}/samples, min/max envelopes), plotted in the selected units and
// downloaded as CSV of the same window (GET /api/runs/{id}/samples.csv: real samples,
// SI with the units in the header). A station run's data is one box's (the archive page's
// box filter: `box=` in both queries) or every box's on one time axis, each box's columns
// prefixed ("B.stroke.X1") and drawn as traces of their own.

import { clear, h } from "../core/dom.js";
import { GROUPS } from "../charts/channels.js";
import { RollingStore } from "../charts/rolling_store.js";
import { TimeSeriesChart } from "../charts/time_series.js";

const MAX_POINTS = 2000;                 // rows asked of the API for the plot (min/max pairs)
const WHOLE_RUN = { id: "run", label: "Whole run", from: 0, to: 1e12 };
// The ring signals the archive keeps (control_worker/worker/shared_state.py DEFAULT_RING_SIGNALS).
const ARCHIVED = new Set(["measured_displacement", "measured_load", "stroke", "force", "actuator_command"]);
const ARCHIVED_GROUPS = GROUPS.filter((g) => ARCHIVED.has(g.signal));
const BOXES = ["A", "B", "C"];           // a station's boxes (backend/db/models.py STATION_BOXES)

/**
 * The windows of a run: the whole run, each function or playlist, and each step (from the
 * end of the box's step before it, or a few seconds before it for the box's first, to its end).
 * @param {object[]} steps StepPublic items, oldest first
 * @param {object[]} activities ActivityPublic items
 * @param {boolean} station whether the run has several boxes: a step's window then names its box
 */
export function runWindows(steps, activities, station = false) {
  const windows = [WHOLE_RUN];
  for (const a of activities) {
    const to = a.t_end ?? 1e12;
    windows.push({ id: `activity-${a.id}`, from: a.t_start, to,
      label: `${a.kind} ${a.id} (${a.outcome || "running"}): t ${a.t_start.toFixed(1)}–`
        + `${a.t_end == null ? "…" : a.t_end.toFixed(1)} s` });
  }
  const previous = new Map();            // box -> the time its last step ended
  for (const s of steps) {
    const box = s.box || "A";
    const from = previous.has(box) ? previous.get(box) : Math.max(0, s.time_s - 5);
    previous.set(box, s.time_s);
    const name = station ? `${box}${s.step}` : String(s.step);
    windows.push({ id: `step-${name}`, from, to: s.time_s,
      label: `${station ? `box ${box} ` : ""}step ${s.step}: t ${from.toFixed(1)}–${s.time_s.toFixed(1)} s` });
  }
  return windows;
}

export class SamplesPanel {
  /**
   * @param {object} options
   * @param {object} options.api core/api.js
   * @param {object} options.units core/units.js
   * @param {(what: string, error: Error) => void} options.fail
   * @param {object} options.run RunPublic
   */
  constructor({ api, units, fail, run }) {
    this.api = api;
    this.units = units;
    this.fail = fail;
    this.run = run;
    this.windows = [WHOLE_RUN];
    this.window = WHOLE_RUN;
    this.box = "";                       // "" every box, or the one box shown
    this.group = ARCHIVED_GROUPS.find((g) => g.signal === "measured_displacement");
    this.chart = null;
    this.loaded = 0;                     // increments per load: a late answer for an old choice is dropped
    this.windowPicker = h("select", { id: "archive-window", "aria-label": "Time window",
      onchange: (e) => this.choose(e.target.value) });
    this.groupPicker = h("select", { id: "archive-signal", "aria-label": "Signal",
      onchange: (e) => { this.group = ARCHIVED_GROUPS.find((g) => g.signal === e.target.value); this.load(); } },
    ...ARCHIVED_GROUPS.map((g) => h("option", { value: g.signal, selected: g === this.group }, g.label)));
    this.status = h("span", { class: "muted", id: "archive-samples-status" });
    this.plot = h("div", { id: "archive-samples" });
    this.element = h("div", { class: "archive-samples" },
      h("div", { class: "run-actions" },
        h("label", { for: "archive-window" }, "Window"), this.windowPicker,
        h("label", { for: "archive-signal" }, "Signal"), this.groupPicker,
        h("button", { type: "button", id: "archive-samples-csv", onclick: () => this.download() },
          "Download CSV of this window"),
        this.status),
      this.plot);
    this.renderWindows();
  }

  /** Show box `box`'s data alone, or ("") every box's. */
  setBox(box) {
    this.box = box;
  }

  /** The windows to choose from (runWindows); keeps the chosen one if it is still there. */
  setWindows(windows) {
    this.windows = windows;
    this.window = windows.find((w) => w.id === this.window.id) || windows[0];
    this.renderWindows();
  }

  renderWindows() {
    clear(this.windowPicker).append(...this.windows.map((w) =>
      h("option", { value: w.id, selected: w === this.window }, w.label)));
  }

  /** Show window `id` (a value of runWindows). */
  choose(id) {
    this.window = this.windows.find((w) => w.id === id) || WHOLE_RUN;
    this.windowPicker.value = this.window.id;
    return this.load();
  }

  query() {
    return `t_from=${this.window.from}&t_to=${this.window.to}${this.box ? `&box=${this.box}` : ""}`;
  }

  async load() {
    const ticket = ++this.loaded;
    let window;
    try {
      window = await this.api.get(`/api/runs/${this.run.id}/samples?${this.query()}&max_points=${MAX_POINTS}`);
    } catch (error) {
      this.fail("continuous data", error);
      return;
    }
    if (ticket !== this.loaded) return;
    this.draw(window);
  }

  draw(window) {
    if (this.chart) this.chart.destroy();
    this.chart = null;
    this.plot.replaceChildren();
    const group = this.group;
    const first = `${group.signal}.${group.names[0]}`;
    // every box's columns when the answer has them prefixed (a station run's, all boxes), else the one box's
    const prefixes = BOXES.map((b) => `${b}.`).filter((prefix) => window.columns.includes(prefix + first));
    if (!prefixes.length) prefixes.push("");
    const traced = prefixes.flatMap((prefix) => group.names.map((name, i) => ({ prefix, name, i })));
    const columns = traced.map((t) => `${t.prefix}${group.signal}.${t.name}`);
    const at = columns.map((c) => window.columns.indexOf(c));
    const time = window.columns.indexOf("time");
    this.element.dataset.rows = String(window.rows.length);
    this.element.dataset.window = this.window.id;
    this.element.dataset.box = this.box || "all";
    if (!window.rows.length || time < 0 || at.some((i) => i < 0)) {
      this.status.textContent = "";
      this.plot.append(h("p", { class: "muted" }, window.columns.length
        ? "No continuous data in this window." : "No continuous data archived in this run."));
      return;
    }
    const decimated = { minmax: " (min/max envelope)", stride: " (every k-th)" };
    this.status.textContent = `${window.rows.length} rows${decimated[window.decimation] || ""}`;
    const store = new RollingStore(["time", ...columns], Math.max(2, window.rows.length));
    for (const row of window.rows) store.push([row[time], ...at.map((i) => row[i])]);
    const kinds = [...new Set(group.kinds)];
    const axisOf = (kind) => (kind === kinds[0] ? "left" : "right");
    const traces = traced.map(({ prefix, name, i }, k) => ({
      column: columns[k], label: `${prefix ? `${prefix[0]} ` : ""}${name} (${this.units.label(group.kinds[i])})`,
      axis: axisOf(group.kinds[i]), toDisplay: (si) => this.units.fromSI(group.kinds[i], si) }));
    const axes = { left: `${group.short || group.label} (${this.units.label(kinds[0])})` };
    if (kinds.length > 1) axes.right = this.units.label(kinds[1]);
    this.chart = new TimeSeriesChart(this.plot, { store, traces, axes, points: window.rows.length, height: 260 });
  }

  async download() {
    const name = `run-${this.run.id}-samples-${this.window.id}${this.box ? `-${this.box}` : ""}.csv`;
    try {
      await this.api.download(`/api/runs/${this.run.id}/samples.csv?${this.query()}`, name);
    } catch (error) {
      this.fail("export of the continuous data", error);
    }
  }

  destroy() {
    this.loaded += 1;
    if (this.chart) this.chart.destroy();
    this.chart = null;
  }
}
