// The function generator's path, as control_worker/control/function_generator.py
// computes it: target(t) = centre + amplitude·w(t), w(0) = 0, |w| ≤ 1, for t in [0, duration].

/** Duration of the motion, s (a sweep counts its cycles at the chirp's mean frequency). */
export function durationS(settings) {
  if (settings.shape === "sweep") return settings.cycles / (0.5 * (settings.frequency_hz + settings.end_frequency_hz));
  return settings.cycles / settings.frequency_hz;
}

/** The unit waveform w(t). */
export function waveform(settings, t) {
  const f = settings.frequency_hz;
  if (settings.shape === "sweep") {
    const rate = (settings.end_frequency_hz - f) / durationS(settings);
    return Math.sin(2 * Math.PI * (f * t + 0.5 * rate * t * t));
  }
  const phase = ((f * t) % 1 + 1) % 1;
  if (settings.shape === "sine") return Math.sin(2 * Math.PI * phase);
  if (settings.shape === "triangle") {
    if (phase < 0.25) return 4 * phase;
    return phase < 0.75 ? 2 - 4 * phase : 4 * phase - 4;
  }
  if (settings.shape === "square") return t === 0 ? 0 : (phase < 0.5 ? 1 : -1);
  return phase;                                      // ramp (sawtooth) 0 → 1
}

/**
 * ``points`` samples of the path over its first ``shownS`` seconds: times (s) and
 * targets (arrays of 6, SI) about ``centre``.
 */
export function samplePath(settings, centre, shownS, points = 600) {
  const times = [];
  const targets = [];
  for (let k = 0; k < points; k += 1) {
    const t = (k / (points - 1)) * shownS;
    const w = waveform(settings, t);
    times.push(t);
    targets.push(centre.map((c, j) => c + settings.amplitude[j] * w));
  }
  return { times, targets };
}

/**
 * The lowest and highest target per axis the worker's envelope check allows for:
 * centre ± |amplitude| (every target lies in that box, whatever the shape).
 */
export function envelopeExtremes(settings, centre) {
  return [centre.map((c, j) => c - Math.abs(settings.amplitude[j])),
    centre.map((c, j) => c + Math.abs(settings.amplitude[j]))];
}
