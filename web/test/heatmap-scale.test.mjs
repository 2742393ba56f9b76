// Unit tests of js/heatmap-scale.js: the heat map's colours say how large a value is, not its rank.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { colourOf, colourSpan, niceCeil } from '../static/js/heatmap-scale.js';

const rgb = (c) => c.match(/\d+/g).map(Number);
const luminance = (c) => { const [r, g, b] = rgb(c); return 0.2126 * r + 0.7152 * g + 0.0722 * b; };

test('the span runs from zero to a round number at or past the largest value', () => {
  assert.deepEqual(colourSpan([7.3, 8.7]), [0, 10]);
  assert.deepEqual(colourSpan([0.012, 0.018]), [0, 0.02]);
  assert.deepEqual(colourSpan([120, 240]), [0, 250]);
  assert.deepEqual(colourSpan([-0.3, 1.7]), [-0.3, 2]);
  assert.deepEqual(colourSpan([0.1, 112.4]), [0, 120]);
  assert.deepEqual(colourSpan([0, 0]), [0, 1]);
  assert.equal(colourSpan([]), null);
  assert.equal(niceCeil(5), 5);
});

test('7.3 % against 8.7 % are close shades, not black against yellow', () => {
  const span = colourSpan([7.3, 8.7]);
  const [low, high] = [colourOf(7.3, span)[0], colourOf(8.7, span)[0]];
  const gap = Math.abs(luminance(high) - luminance(low));
  assert.ok(gap < 60, `the two shades differ by ${gap} of 255 in luminance (${low}, ${high})`);
  // The ends of the scale are still far apart: zero is dark, the top bright.
  assert.ok(luminance(colourOf(10, span)[0]) - luminance(colourOf(0, span)[0]) > 150);
  assert.equal(colourOf(0, span)[1], true, 'white text on the dark end');
});
