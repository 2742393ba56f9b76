// plots.js's pure parts: the predicted θ interpolated onto the plotted times, the live ring buffer,
// the thinning that keeps a live window to a bounded number of points, and the scope's spans,
// tick labels, legend read-outs and captions.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { predictedAt, LiveWindow, decimationFor, thinFrame, SIGNAL_PLOTS, PREDICTED, lastValue, scopeYRange, scopeXSpan,
  plainTicks, runOutcome, scopeCaption } from '../static/js/plots.js';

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

test('lastValue is the newest number of a column, null before any', () => {
  assert.equal(lastValue([1, 2, 3]), 3);
  assert.equal(lastValue([1, 2, null, undefined, Number.NaN]), 2, 'gaps and the missing are skipped');
  assert.equal(lastValue([null, null]), null);
  assert.equal(lastValue([]), null);
  assert.equal(lastValue(undefined), null);
});

test('scopeYRange: fixed limits, else the envelope, else the data widened to the minimum span', () => {
  assert.deepEqual(scopeYRange([29.96, 30], { minSpan: 2 }), [28.98, 30.98], 'a held pressure is not a 0.04 psi band');
  assert.deepEqual(scopeYRange([29.96, 30], { envelope: [0, 60], minSpan: 2 }), [0, 60], 'at rest: the envelope');
  assert.deepEqual(scopeYRange([0, 5], { limits: [-1, 8], envelope: [-20, 20] }), [-1, 8], 'the scope tools win');
  assert.deepEqual(scopeYRange([0, 5], { minSpan: 1 }), [0, 5], 'wide enough already');
  assert.deepEqual(scopeYRange([0, 5]), [0, 5]);
  assert.deepEqual(scopeYRange([null, null], { minSpan: 1 }), [null, null], 'no data: uPlot decides');
});

test('scopeXSpan: the seconds before now at rest, else the window in run time', () => {
  assert.deepEqual(scopeXSpan('rest', 1160.5, 10), [-10, 0], 'never the core clock');
  assert.deepEqual(scopeXSpan('run', 3, 10), [0, 10], 'a young run from its start');
  assert.deepEqual(scopeXSpan('ended', 12.5, 10), [2.5, 12.5], 'the window that ends at the last sample');
  assert.deepEqual(scopeXSpan('ended', 2, 30), [0, 30]);
});

test('plainTicks: as many decimals as the ticks need, no digit grouping', () => {
  assert.deepEqual(plainTicks([1160, 1160.5, 1161]), ['1160.0', '1160.5', '1161.0']);
  assert.deepEqual(plainTicks([0, 2, 4]), ['0', '2', '4']);
  assert.deepEqual(plainTicks([-10, -7.5, -5, -2.5, 0]), ['-10.0', '-7.5', '-5.0', '-2.5', '0.0']);
  assert.deepEqual(plainTicks([0.25, 0.5, 0.75]), ['0.25', '0.50', '0.75']);
  assert.deepEqual(plainTicks([0.1 + 0.2, 0.4]), ['0.3', '0.4'], 'float noise is not a decimal');
  assert.deepEqual(plainTicks([-1e-12, 1]), ['0', '1'], 'no "-0"');
});

test('runOutcome and scopeCaption say how the last run left the scope', () => {
  assert.equal(runOutcome({ kind: 'tripped', trip: { reason: 'estop', t_s: 4.2 }, run_id: 12 }), 'tripped (estop)');
  assert.equal(runOutcome({ kind: 'experiment_ended', reason: 'completed', run_id: 12 }), 'ended (completed)');
  assert.equal(runOutcome({ kind: 'experiment_ended', reason: 'stopped' }), 'ended (stopped)');
  assert.equal(runOutcome({ kind: 'experiment_ended', reason: 'tripped', trip: { reason: 'angle_limit' } }), 'tripped (angle_limit)');
  assert.equal(runOutcome({ kind: 'experiment_ended', reason: 'watchdog' }), 'tripped (watchdog)');
  const frozen = scopeCaption({ state: 'ended', run: 12, outcome: 'tripped (estop)', windowS: 10 });
  assert.ok(frozen.startsWith('Run 12 — tripped (estop)') && frozen.includes('frozen') && frozen.includes('10 s'), frozen);
  assert.ok(scopeCaption({ state: 'ended', run: 12, outcome: null, windowS: 10 }).includes('Run 12 — ended'));
  assert.ok(scopeCaption({ state: 'ended', run: 12, outcome: 'ended (completed)', windowS: 10, starting: true }).includes('next run is starting'));
  assert.ok(scopeCaption({ state: 'run', run: 13, windowS: 10 }).startsWith('Run 13: live'));
  assert.ok(scopeCaption({ state: 'rest', run: null, windowS: 5 }).includes('at rest'));
});
