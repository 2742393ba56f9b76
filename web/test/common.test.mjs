// common.js and labels.js: number formatting, metric labels (unknown metrics still show), the
// settling of a run, lists, roles in the contract's order, and the label fallbacks.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { fmt, fmtMetric, metricLabel, settling, splitList, roleAtLeast, gainLabel, IDENTIFICATION, mayAct, describeReference, describeExperiment, runLegend } from '../static/js/common.js';
import { labelOf, unitOf, inReadingOrder } from '../static/js/labels.js';

test('fmt: decimals, an en dash for nothing, small and huge numbers keep their digits', () => {
  assert.equal(fmt(1.23456), '1.235');
  assert.equal(fmt(2, 0), '2');
  assert.equal(fmt(null), '–');
  assert.equal(fmt(undefined), '–');
  assert.equal(fmt(Number.NaN), '–');
  assert.equal(fmt('text'), 'text');
  assert.equal(fmt(0), '0.000');
  assert.equal(fmt(0.00512, 3), '0.00512');
  assert.equal(fmt(1.5e-5, 3), '1.50e-5');
  assert.equal(fmt(2.5e7, 3), '2.50e+7');
});

test('metrics: labels with units, digits, booleans, oscillations, and unknown metrics by name', () => {
  assert.equal(metricLabel('overshoot_pct'), 'Overshoot (%)');
  assert.equal(metricLabel('settled'), 'Settled');
  assert.equal(metricLabel('brand_new_metric_s'), 'brand_new_metric_s');
  assert.equal(fmtMetric('overshoot_pct', 12.345), '12.3');
  assert.equal(fmtMetric('overruns', 3), '3');
  assert.equal(fmtMetric('brand_new_metric_s', 1.23456), '1.235');
  assert.equal(fmtMetric('settled', true), 'yes');
  assert.equal(fmtMetric('sustained_oscillation', { amplitude_deg: 1.234, frequency_hz: 2.06 }), '1.23° at 2.1 Hz');
  assert.equal(metricLabel('kc_m3', IDENTIFICATION), 'Kc (m³)');
  assert.equal(fmtMetric('kc_m3', 0.0000123, IDENTIFICATION), '1.230e-5');
});

test('settling: oscillating, unsettled, settled, or not a step', () => {
  assert.equal(settling(null), null);
  assert.equal(settling({}), null);
  assert.equal(settling({ settled: true }), 'settled');
  assert.equal(settling({ settled: false }), 'unsettled');
  assert.equal(settling({ settled: false, sustained_oscillation: { amplitude_deg: 1, frequency_hz: 2 } }), 'oscillating');
});

test('splitList trims and drops empties', () => {
  assert.deepEqual(splitList(' a, b ,,c '), ['a', 'b', 'c']);
  assert.deepEqual(splitList(''), []);
});

test('roles in the contract\'s order; mayAct refuses to guess before the contract is read', () => {
  const roles = ['viewer', 'operator', 'admin'];
  assert.equal(roleAtLeast(roles, 'admin', 'operator'), true);
  assert.equal(roleAtLeast(roles, 'operator', 'operator'), true);
  assert.equal(roleAtLeast(roles, 'viewer', 'operator'), false);
  assert.equal(roleAtLeast(roles, 'stranger', 'viewer'), false);
  assert.equal(roleAtLeast(roles, 'admin', 'emperor'), false);
  assert.throws(() => mayAct('operator'), /ready\(\)/);
});

test('labels: the table\'s, else the name and its suffix\'s unit; reading order', () => {
  assert.deepEqual(gainLabel('kp'), ['Kp', 'psi/rad']);
  assert.deepEqual(gainLabel('lpf_tau_s'), ['Filter τ', 's']);
  assert.deepEqual(gainLabel('kd_new'), ['kd_new', '']);
  assert.equal(labelOf('small_gain_margin'), 'the gain margin is small');
  assert.equal(labelOf('new_reason'), 'new_reason');
  assert.equal(unitOf('dp_psi'), 'psi, comma-separated');
  assert.equal(unitOf('depth_psi'), 'psi');
  assert.deepEqual(inReadingOrder(['ki', 'kind', 'kp', 'lpf_tau_s', 'kfp']), ['kp', 'ki', 'kfp', 'lpf_tau_s', 'kind']);
});

test('a run or a queued item says what it was: its reference, duration, law and gains', () => {
  const step = (amplitude) => ({ muscle: 'rub-125', reference: { kind: 'step', amplitude_deg: amplitude }, duration_s: 3 });
  // 2°, 5° and 8° steps no longer look alike.
  assert.deepEqual([2, 5, 8].map((a) => describeReference(step(a))), ['step 2.0° · 3.0 s', 'step 5.0° · 3.0 s', 'step 8.0° · 3.0 s']);
  assert.equal(describeReference({ reference: { kind: 'sine', amplitude_deg: 4, period_s: 2 } }), 'sine 4.0° / 2.00 s');
  assert.equal(describeReference({}), '');
  assert.equal(describeExperiment({ ...step(5), controller: { kind: 'pi', kp: 65, ki: 1000 }, acknowledge: ['saturated'] }),
    'step 5.0° · 3.0 s · pi Kp 65 Ki 1000 · acknowledged: saturated');
  assert.equal(describeExperiment({ reference: { kind: 'static' } }), 'static · open loop');
  assert.equal(describeExperiment(null), '');
});

test('runLegend: a compared run by its id, law and gains, reference amplitude and muscle', () => {
  const run = { id: 12, muscle: 'am-02', controller_kind: 'pi', reference_kind: 'step',
    spec: { controller: { kind: 'pi', kp: 60 }, reference: { kind: 'step', amplitude_deg: 5 } } };
  assert.equal(runLegend(run), 'run 12 · pi kp 60 · step 5.0° · AM-02');
  assert.equal(runLegend({ id: 3, muscle: 'rub-125', reference_kind: 'free_vibration',
    spec: { reference: { kind: 'free_vibration', initial_deg: 10 } } }), 'run 3 · open loop · free_vibration 10.0° · RUB-125');
  const many = { ...run, spec: { ...run.spec, controller: { kind: 'pi_ff', kp: 1, ki: 2, kfp: 3 } }, controller_kind: 'pi_ff' };
  assert.equal(runLegend(many), 'run 12 · pi_ff kp 1 ki 2 … · step 5.0° · AM-02');
});
