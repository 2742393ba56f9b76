// plots.js's pure parts: the predicted θ interpolated onto the plotted times, the live ring buffer,
// and the thinning that keeps a live window to a bounded number of points.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { predictedAt, LiveWindow, decimationFor, thinFrame, SIGNAL_PLOTS, PREDICTED } from '../static/js/plots.js';

test('predictedAt interpolates the trace, null outside it', () => {
  const trace = { t_s: [0, 1, 2], theta_deg: [0, 10, 20] };
  assert.deepEqual(predictedAt(trace, [-1, 0, 0.5, 1.5, 2, 3]), [null, 0, 5, 15, 20, null]);
  assert.deepEqual(predictedAt(null, [0, 1]), [null, null]);
  assert.deepEqual(predictedAt({ t_s: [0], theta_deg: [1] }, [0]), [null], 'one point is no trace');
  assert.ok(SIGNAL_PLOTS.angle.columns.includes(PREDICTED));
});

test('LiveWindow keeps the newest samples and views the last seconds in time order', () => {
  const w = new LiveWindow(2, 4);
  assert.deepEqual(w.view(10), [[], [], []]);
  for (let i = 0; i < 6; i += 1) w.push(i, [i * 10, -i]);
  assert.deepEqual(w.view(10), [[2, 3, 4, 5], [20, 30, 40, 50], [-2, -3, -4, -5]], 'capacity 4: the oldest went');
  assert.deepEqual(w.view(1), [[4, 5], [40, 50], [-4, -5]]);
  w.clear();
  assert.deepEqual(w.view(10), [[], [], []]);
});

test('decimationFor: at most `points` points per window', () => {
  assert.equal(decimationFor(1000, 10, 2000), 5);
  assert.equal(decimationFor(1000, 2, 2000), 1);
  assert.equal(decimationFor(1000, 30, 2000), 15);
  assert.equal(decimationFor(0, 10, 2000), 1);
  assert.equal(decimationFor(1000, Number.NaN, 2000), 1);
});

test('thinFrame keeps every n-th sample across frames, missing columns undefined', () => {
  const kept = [];
  const push = (t, values) => kept.push([t, ...values]);
  let { skip, received } = thinFrame({ t_s: [0, 1, 2, 3, 4], a: [0, 10, 20, 30, 40] }, ['a', 'b'], 2, 0, push);
  assert.equal(received, 5);
  assert.deepEqual(kept, [[1, 10, undefined], [3, 30, undefined]]);
  ({ skip } = thinFrame({ t_s: [5, 6], a: [50, 60] }, ['a', 'b'], 2, skip, push));
  assert.deepEqual(kept.map(([t]) => t), [1, 3, 5], 'the count carries over');
  assert.equal(skip, 1);
  const all = [];
  thinFrame({ t_s: [0, 1] }, ['a'], 1, 0, (t) => all.push(t));
  assert.deepEqual(all, [0, 1]);
  assert.deepEqual(thinFrame({}, ['a'], 1, 3, push), { skip: 3, received: 0 });
});
