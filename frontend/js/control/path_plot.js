// A path against its limits on a <canvas>: one strip per moving channel, the
// allowed band shaded, the path drawn over it, red where it leaves the band.

const STRIP_HEIGHT_PX = 86;
const MARGIN = { left: 64, right: 10, top: 6, bottom: 18 };

function cssVar(name, fallback) {
  const value = getComputedStyle(document.documentElement).getPropertyValue(name).trim();
  return value || fallback;
}

/**
 * Draw ``channels`` on ``canvas``: each {label, unit, xs, ys, lower, upper} in the
 * user's units (lower/upper: the band, or null). ``xLabel`` names the x axis.
 */
export function drawPaths(canvas, channels, xLabel) {
  const width = Math.max(280, canvas.parentElement ? canvas.parentElement.clientWidth : 480);
  const height = Math.max(1, channels.length) * STRIP_HEIGHT_PX;
  const ratio = window.devicePixelRatio || 1;
  canvas.width = Math.round(width * ratio);
  canvas.height = Math.round(height * ratio);
  canvas.style.width = `${width}px`;
  canvas.style.height = `${height}px`;
  const g = canvas.getContext("2d");
  g.setTransform(ratio, 0, 0, ratio, 0, 0);
  g.clearRect(0, 0, width, height);
  const fg = cssVar("--fg", "#222");
  const muted = cssVar("--muted", "#777");
  const ok = cssVar("--ok", "#2a8a3a");
  const danger = cssVar("--danger", "#c62828");
  const accent = cssVar("--accent", "#1565c0");
  g.font = "12px sans-serif";
  if (!channels.length) {
    g.fillStyle = muted;
    g.fillText("no moving channel: set an amplitude or a target", 10, 20);
    return;
  }
  channels.forEach((channel, k) => {
    const top = k * STRIP_HEIGHT_PX + MARGIN.top;
    const plotH = STRIP_HEIGHT_PX - MARGIN.top - MARGIN.bottom;
    const plotW = width - MARGIN.left - MARGIN.right;
    const values = [...channel.ys];
    if (channel.lower !== null) values.push(channel.lower, channel.upper);
    let low = Math.min(...values);
    let high = Math.max(...values);
    if (high - low < 1e-12) { low -= 1; high += 1; }
    const pad = 0.08 * (high - low);
    low -= pad; high += pad;
    const x0 = channel.xs[0];
    const x1 = channel.xs[channel.xs.length - 1] > x0 ? channel.xs[channel.xs.length - 1] : x0 + 1;
    const px = (x) => MARGIN.left + ((x - x0) / (x1 - x0)) * plotW;
    const py = (y) => top + plotH - ((y - low) / (high - low)) * plotH;
    if (channel.lower !== null) {
      g.fillStyle = ok;
      g.globalAlpha = 0.12;
      g.fillRect(MARGIN.left, py(channel.upper), plotW, py(channel.lower) - py(channel.upper));
      g.globalAlpha = 1;
      g.strokeStyle = danger;
      g.setLineDash([4, 3]);
      for (const bound of [channel.lower, channel.upper]) {
        g.beginPath();
        g.moveTo(MARGIN.left, py(bound));
        g.lineTo(MARGIN.left + plotW, py(bound));
        g.stroke();
      }
      g.setLineDash([]);
    }
    g.lineWidth = 1.5;
    for (let i = 1; i < channel.xs.length; i += 1) {
      const outside = channel.lower !== null
        && (channel.ys[i] < channel.lower || channel.ys[i] > channel.upper);
      g.strokeStyle = outside ? danger : accent;
      g.beginPath();
      g.moveTo(px(channel.xs[i - 1]), py(channel.ys[i - 1]));
      g.lineTo(px(channel.xs[i]), py(channel.ys[i]));
      g.stroke();
    }
    if (channel.xs.length === 1) {
      g.fillStyle = accent;
      g.fillRect(px(channel.xs[0]) - 2, py(channel.ys[0]) - 2, 4, 4);
    }
    g.lineWidth = 1;
    g.fillStyle = fg;
    g.fillText(`${channel.label} (${channel.unit})`, 4, top + 12);
    g.fillStyle = muted;
    g.fillText(high.toPrecision(3), 4, top + 26);
    g.fillText(low.toPrecision(3), 4, top + plotH);
    g.fillText(`${xLabel} ${x0.toPrecision(3)} … ${x1.toPrecision(3)}`, MARGIN.left, top + plotH + 13);
  });
}
