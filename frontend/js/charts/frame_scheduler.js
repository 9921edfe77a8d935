// Redraw batching: charts mark themselves dirty when data arrives, and every dirty chart
// is redrawn once in the next animation frame, so a chart never redraws faster than the
// display, however fast telemetry comes. Browsers run no animation frames for a hidden
// page; on top of that nothing is scheduled while `document.hidden`, and the charts left
// dirty are drawn once when the page is shown again.

const dirty = new Set();
let frame = 0;

function flush() {
  frame = 0;
  const charts = [...dirty];
  dirty.clear();
  for (const chart of charts) chart.draw();
}

function request() {
  if (!frame && !document.hidden && dirty.size) frame = requestAnimationFrame(flush);
}

document.addEventListener("visibilitychange", request);

/** Draw `chart` (anything with a draw() method) in the next animation frame. */
export function scheduleDraw(chart) {
  dirty.add(chart);
  request();
}

/** Forget a chart that is being destroyed. */
export function cancelDraw(chart) {
  dirty.delete(chart);
}
