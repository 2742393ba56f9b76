// The heat map's colour scale: which values its darkest and brightest colours stand for, and the
// colour of a value. The scale starts at zero (or spans zero) and ends at a round number past the
// largest value, so that the colours say how large a value is, not merely its rank: 7.3 % against
// 8.7 % overshoot are two close shades, not black against yellow.

/** The smallest round number (1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6 or 8 times a power of ten) at or above `x` (x > 0). */
export function niceCeil(x) {
  const power = 10 ** Math.floor(Math.log10(x));
  const step = [1, 1.2, 1.5, 2, 2.5, 3, 4, 5, 6, 8, 10].find((s) => s * power >= x * (1 - 1e-12));
  return Number((step * power).toPrecision(12));
}

/**
 * The span [lo, hi] the colours cover for these values: from zero (or the round number below the
 * smallest, when it is negative) to the round number at or above the largest; [0, 1] when every
 * value is zero.
 */
export function colourSpan(values) {
  const finite = values.filter(Number.isFinite);
  if (!finite.length) return null;
  const min = Math.min(0, ...finite);
  const max = Math.max(0, ...finite);
  const hi = max > 0 ? niceCeil(max) : 0;
  const lo = min < 0 ? -niceCeil(-min) : 0;
  return hi === lo ? [0, 1] : [lo, hi];
}

/** A perceptually ordered ramp (viridis, five stops): low dark purple, high yellow. */
const STOPS = [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]];

/** The colour of `value` on the span [lo, hi], and whether it is dark (white text on it). */
export function colourOf(value, [lo, hi]) {
  const f = Math.min(1, Math.max(0, (value - lo) / (hi - lo))) * (STOPS.length - 1);
  const i = Math.min(STOPS.length - 2, Math.floor(f));
  const t = f - i;
  const rgb = STOPS[i].map((c, k) => Math.round(c + (STOPS[i + 1][k] - c) * t));
  return [`rgb(${rgb.join(',')})`, f < 2.2];
}
