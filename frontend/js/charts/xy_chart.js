// An X–Y chart (uPlot mode 2) of two columns of a RollingStore, e.g. force against
// displacement (a hysteresis loop): the points joined in time order, the newest marked.
// Drawn at most once per animation frame, like TimeSeriesChart.

import { lastText, StoreChart } from "./store_chart.js";
import { axisStyle, TRACE_COLORS } from "./theme.js";

/**
 * A uPlot `paths` builder: a polyline through the points in order, a ring on the newest,
 * and with `markers` a dot on every point (discrete data such as a run's steps).
 */
function polyline({ markers }) {
  return (u, seriesIndex) => {
    const [xs, ys] = u.data[seriesIndex];
    const line = new Path2D();
    const dots = markers ? new Path2D() : null;
    const dot = 2.5 * devicePixelRatio;
    let started = false;
    let lastX = null;
    let lastY = null;
    for (let i = 0; i < xs.length; i++) {
      if (xs[i] == null || ys[i] == null) {
        started = false;
        continue;
      }
      const px = u.valToPos(xs[i], "x", true);
      const py = u.valToPos(ys[i], "y", true);
      if (started) line.lineTo(px, py);
      else line.moveTo(px, py);
      started = true;
      if (dots) {
        dots.moveTo(px + dot, py);
        dots.arc(px, py, dot, 0, 2 * Math.PI);
      }
      lastX = px;
      lastY = py;
    }
    if (lastX != null) {
      const r = 4 * devicePixelRatio;
      line.moveTo(lastX + r, lastY);
      line.arc(lastX, lastY, r, 0, 2 * Math.PI);
    }
    return { stroke: line, fill: dots, clip: null, flags: 0 };
  };
}

const MIN_Y_AXIS_PX = 40;

/**
 * uPlot's axis ``size`` callback for the y axis: room for its widest tick label (ticks,
 * gap and text), so the values never run into the axis label beside them ("-0.005" over
 * "Load (measured): Fx"); uPlot calls it again while the sizes settle, and its second
 * answer is kept.
 */
function fitTickLabels(u, values, axisIndex, cycle) {
  const axis = u.axes[axisIndex];
  if (cycle > 1) return axis._size;
  let size = axis.ticks.size + axis.gap;
  const longest = (values ?? []).reduce((widest, v) => (String(v).length > widest.length ? String(v) : widest), "");
  if (longest) {
    u.ctx.font = axis.font[0];
    size += u.ctx.measureText(longest).width / devicePixelRatio;
  }
  return Math.ceil(Math.max(size, MIN_Y_AXIS_PX));
}

export class XYChart extends StoreChart {
  /**
   * @param {HTMLElement} root
   * @param {object} options
   * @param {import("./rolling_store.js").RollingStore} options.store
   * @param {{column: string, label: string, toDisplay?: (si: number) => number}} options.x
   * @param {{column: string, label: string, toDisplay?: (si: number) => number}} options.y
   * @param {number} [options.points] rows shown (default: the store's capacity)
   * @param {number} [options.height] px (default 320)
   * @param {boolean} [options.markers] a dot on every point (default false)
   */
  constructor(root, { store, x, y, points = store.capacity, height = 320, markers = false }) {
    super(root, store, points, height);
    this.x = x;
    this.y = y;
    this.markers = markers;
    this.since = 0;                 // store.count when the plot was last cleared
    root.classList.add("chart", "chart-xy");
    this.ready = this.create();
  }

  options() {
    return {
      mode: 2,
      legend: { show: false },
      cursor: { show: false, drag: { x: false, y: false } },
      scales: { x: { time: false, auto: true }, y: { auto: true } },
      axes: [axisStyle(this.x.label, 2), { ...axisStyle(this.y.label, 3), size: fitTickLabels, labelGap: 4 }],
      series: [
        {},
        {
          label: `${this.y.label} vs ${this.x.label}`,
          stroke: TRACE_COLORS[0],
          width: 1.5,
          fill: TRACE_COLORS[0],
          paths: polyline({ markers: this.markers }),
          points: { show: false },
          facets: [{ scale: "x", auto: true }, { scale: "y", auto: true }],
        },
      ],
    };
  }

  /** Start the trace afresh from the next row (the store keeps its rows for other charts). */
  clear() {
    this.since = this.store.count;
    this.drawnVersion = -1;
    this.update();
  }

  data() {
    if (this.store.count < this.since) this.since = 0;           // the store was refilled (a new history)
    const rows = Math.min(this.points, this.store.count - this.since);
    const [xs, ys] = this.store.window([this.x.column, this.y.column], rows);
    const show = (column, convert) => (convert ? column.map((v) => (v == null ? null : convert(v))) : column);
    return [null, [show(xs, this.x.toDisplay), show(ys, this.y.toDisplay)]];
  }

  mark(data) {
    const [xs, ys] = data[1];
    this.root.dataset.points = String(xs.length);
    this.root.dataset.lastX = lastText(xs);
    this.root.dataset.lastY = lastText(ys);
  }
}
