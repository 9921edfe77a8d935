// A rolling time-series chart (uPlot): the newest `points` rows of a RollingStore, drawn at
// most once per animation frame (frame_scheduler.js). Values are stored in SI units and
// converted for display at draw time, so a change of units needs no new data.

import { loadUPlot } from "./uplot_loader.js";
import { cancelDraw, scheduleDraw } from "./frame_scheduler.js";
import { axisStyle, TRACE_COLORS } from "./theme.js";

/**
 * @typedef {object} Trace
 * @property {string} column store column
 * @property {string} label legend text
 * @property {"left"|"right"} [axis] which y axis (default left)
 * @property {(si: number) => number} [toDisplay] SI → display units
 */

export class TimeSeriesChart {
  /**
   * @param {HTMLElement} root container (the chart fills its width)
   * @param {object} options
   * @param {import("./rolling_store.js").RollingStore} options.store
   * @param {string} [options.time] time column (s), default "time"
   * @param {Trace[]} options.traces
   * @param {{left: string, right?: string}} options.axes y-axis labels (with units)
   * @param {number} [options.points] rows shown (default 400)
   * @param {number} [options.height] px (default 240)
   */
  constructor(root, { store, time = "time", traces, axes, points = 400, height = 240 }) {
    this.root = root;
    this.store = store;
    this.time = time;
    this.traces = traces;
    this.axes = axes;
    this.points = points;
    this.height = height;
    this.plot = null;
    this.drawnVersion = -1;
    this.draws = 0;
    this.destroyed = false;
    root.classList.add("chart");
    this.ready = this.create();
  }

  async create() {
    const uPlot = await loadUPlot();
    if (this.destroyed) return;
    const hasRight = this.traces.some((t) => t.axis === "right");
    const series = [{ label: "t (s)", value: (u, v) => (v == null ? "" : v.toFixed(3)) }];
    this.traces.forEach((trace, i) => {
      series.push({
        label: trace.label,
        stroke: TRACE_COLORS[i % TRACE_COLORS.length],
        width: 1.5,
        scale: trace.axis === "right" ? "right" : "left",
        dash: trace.axis === "right" ? [6, 3] : undefined,
        points: { show: false },
        value: (u, v) => (v == null ? "–" : v.toPrecision(4)),
      });
    });
    const axes = [axisStyle("t (s)", 2), axisStyle(this.axes.left, 3)];
    if (hasRight) axes.push({ ...axisStyle(this.axes.right, 1), scale: "right" });
    axes[1].scale = "left";
    this.plot = new uPlot({
      width: Math.max(this.root.clientWidth, 200),
      height: this.height,
      series,
      axes,
      scales: { x: { time: false }, left: { auto: true }, right: { auto: true } },
      legend: { live: false },
      cursor: { drag: { x: false, y: false } },
    }, this.data(), this.root);
    this.resizer = new ResizeObserver(() => this.resize());
    this.resizer.observe(this.root);
    this.update();
  }

  data() {
    const [t, ...columns] = this.store.window([this.time, ...this.traces.map((tr) => tr.column)], this.points);
    const shown = columns.map((column, i) => {
      const convert = this.traces[i].toDisplay;
      return convert ? column.map((v) => (v == null ? null : convert(v))) : column;
    });
    return [t, ...shown];
  }

  /** New data may be in the store: draw in the next frame. */
  update() {
    if (this.plot && this.store.version !== this.drawnVersion) scheduleDraw(this);
  }

  /** Redraw now (the scheduler calls this once per frame at most). */
  draw() {
    if (!this.plot) return;
    this.drawnVersion = this.store.version;
    const data = this.data();
    this.plot.setData(data);
    this.draws += 1;
    this.root.dataset.points = String(data[0].length);
    this.root.dataset.draws = String(this.draws);
    const first = data[1];
    this.root.dataset.last = first.length && first[first.length - 1] != null ? String(first[first.length - 1]) : "";
  }

  resize() {
    if (!this.plot) return;
    const width = Math.max(this.root.clientWidth, 200);
    if (width !== this.plot.width) this.plot.setSize({ width, height: this.height });
  }

  destroy() {
    this.destroyed = true;
    cancelDraw(this);
    if (this.resizer) this.resizer.disconnect();
    if (this.plot) this.plot.destroy();
    this.plot = null;
  }
}
