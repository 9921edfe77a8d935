// Colours for canvas drawing: the page's CSS variables (app.css) where they exist, and one
// trace palette, distinguishable on light and dark backgrounds and in greyscale order.

export const TRACE_COLORS = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b"];

/** The computed value of CSS variable `name` on <html>, or `fallback`. */
export function cssColor(name, fallback) {
  const value = getComputedStyle(document.documentElement).getPropertyValue(name).trim();
  return value || fallback;
}

/** uPlot axis options in the page's colours. */
export function axisStyle(label, side) {
  const fg = cssColor("--fg", "#222");
  const grid = cssColor("--border", "#ccc");
  return {
    label,
    side,
    stroke: fg,
    grid: { show: side === 2 || side === 3, stroke: grid, width: 1 },
    ticks: { stroke: grid, width: 1 },
    labelSize: 18,
    size: 52,
    font: "12px system-ui, sans-serif",
    labelFont: "12px system-ui, sans-serif",
  };
}
