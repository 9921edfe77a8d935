// Client-side checks against the limits in force (GET /api/settings/limits, SI).
// The worker checks again before any motion: these only refuse early, with the reason.

/**
 * Messages for the values of ``points`` (arrays of 6, SI) outside ``band`` {lower, upper}
 * on the channels ``axes`` (indices; all six by default); ``format(j, value)`` shows a value.
 */
export function outsideBand(band, points, names, format, axes = [0, 1, 2, 3, 4, 5]) {
  if (!band || !points.length) return [];
  const problems = [];
  for (const j of axes) {
    let low = Infinity;
    let high = -Infinity;
    for (const point of points) {
      low = Math.min(low, point[j]);
      high = Math.max(high, point[j]);
    }
    if (low < band.lower[j]) {
      problems.push(`${names[j]} reaches ${format(j, low)}, below the limit ${format(j, band.lower[j])}`);
    }
    if (high > band.upper[j]) {
      problems.push(`${names[j]} reaches ${format(j, high)}, above the limit ${format(j, band.upper[j])}`);
    }
  }
  return problems;
}
