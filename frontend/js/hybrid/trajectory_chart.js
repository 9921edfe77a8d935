// A trajectory (the report's Fig. 8.5: a pier top's path, local x against y): an X–Y chart
// whose two axes span the same length, centred on the path, so that a path along x is not
// drawn as noise in y blown up to the full height.

import { XYChart } from "../charts/xy_chart.js";

const MARGIN = 1.05;            // the span over the path's larger extent

/** [min, max] of the finite values of `values`, or null when there are none. */
function extent(values) {
  let low = Infinity;
  let high = -Infinity;
  for (const v of values) {
    if (v == null || !Number.isFinite(v)) continue;
    if (v < low) low = v;
    if (v > high) high = v;
  }
  return low <= high ? [low, high] : null;
}

export class TrajectoryChart extends XYChart {
  options(uPlot) {
    const options = super.options(uPlot);
    const range = (axis) => (u, min, max) => {
      const [xs, ys] = u.data[1] || [[], []];
      const both = [extent(xs), extent(ys)];
      if (!both[0] || !both[1]) return [min, max];
      const span = Math.max(both[0][1] - both[0][0], both[1][1] - both[1][0]) * MARGIN || 1;
      const centre = (both[axis][0] + both[axis][1]) / 2;
      return [centre - span / 2, centre + span / 2];
    };
    options.scales = { x: { time: false, auto: true, range: range(0) }, y: { auto: true, range: range(1) } };
    return options;
  }
}
