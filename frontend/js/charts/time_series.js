// A rolling time-series chart (uPlot): the newest `points` rows of a RollingStore, drawn at
// most once per animation frame (frame_scheduler.js). Values are stored in SI units and
// converted for display at draw time, so a change of units needs no new data.

import { lastText, StoreChart } from "./store_chart.js";
import { axisStyle, TRACE_COLORS } from "./theme.js";

/**
 * @typedef {object} Trace
 * @property {string} column store column
 * @property {string} label legend text
 * @property {"left"|"right"} [axis] which y axis (default left)
 * @property {(si: number) => number} [toDisplay] SI → display units
 */

export class TimeSeriesChart extends StoreChart {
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
    super(root, store, points, height);
    this.time = time;
    this.traces = traces;
    this.axes = axes;
    root.classList.add("chart");
    this.ready = this.create();
  }

  options() {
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
    return {
      series,
      axes,
      scales: { x: { time: false }, left: { auto: true }, right: { auto: true } },
      legend: { live: false },
      cursor: { drag: { x: false, y: false } },
    };
  }

  data() {
    const [t, ...columns] = this.store.window([this.time, ...this.traces.map((tr) => tr.column)], this.points);
    const shown = columns.map((column, i) => {
      const convert = this.traces[i].toDisplay;
      return convert ? column.map((v) => (v == null ? null : convert(v))) : column;
    });
    return [t, ...shown];
  }

  mark(data) {
    this.root.dataset.points = String(data[0].length);
    this.root.dataset.first = data[0].length ? String(data[0][0]) : "";     // the oldest time shown (s)
    this.root.dataset.last = lastText(data[1]);
  }
}
