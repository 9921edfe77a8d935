// What every uPlot chart over a RollingStore shares: uPlot loaded on first use, drawn at most
// once per animation frame when the store has changed (frame_scheduler.js), sized to its
// container, and `data-points` / `data-draws` on its root for the tests and the bench.

import { loadUPlot } from "./uplot_loader.js";
import { cancelDraw, scheduleDraw } from "./frame_scheduler.js";

export class StoreChart {
  /**
   * @param {HTMLElement} root container (the chart fills its width)
   * @param {import("./rolling_store.js").RollingStore} store
   * @param {number} points rows shown at most
   * @param {number} height px
   */
  constructor(root, store, points, height) {
    this.root = root;
    this.store = store;
    this.points = points;
    this.height = height;
    this.plot = null;
    this.drawnVersion = -1;
    this.draws = 0;
    this.destroyed = false;
  }

  /** Load uPlot and make the plot with the subclass's `options(uPlot)` and `data()`. */
  async create() {
    const uPlot = await loadUPlot();
    if (this.destroyed) return;
    this.plot = new uPlot({ width: Math.max(this.root.clientWidth, 200), height: this.height,
                            ...this.options(uPlot) }, this.data(), this.root);
    this.resizer = new ResizeObserver(() => this.resize());
    this.resizer.observe(this.root);
    this.update();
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
    this.root.dataset.draws = String(this.draws);
    this.mark(data);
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

/** The last value of a column as dataset text ("" when empty or missing). */
export function lastText(column) {
  return column.length && column[column.length - 1] != null ? String(column[column.length - 1]) : "";
}
