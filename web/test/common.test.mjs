// common.js and labels.js: number formatting, metric labels (unknown metrics still show), the
// settling of a run, lists, roles in the contract's order, and the label fallbacks.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { fmt, fmtMetric, metricLabel, settling, splitList, roleAtLeast, gainLabel, IDENTIFICATION, METRICS, mayAct, describeReference, describeExperiment, runLegend,
  fixed, fmtQuantity, fmtGain, headline, headlineText, compareHeadlines } from '../static/js/common.js';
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
  assert.equal(fmtMetric('sustained_oscillation', { amplitude_deg: 1.234, frequency_hz: 2.06 }), '1.234° at 2.06 Hz');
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

test('one format per quantity: a quantity\'s values always read alike, small ones too', () => {
  // The steady-state errors that read `0.000560` beside `-4.00e-5`: both to the milli-degree now.
  assert.deepEqual([0.00056, -0.00004, 1.23456].map((v) => fmtMetric('steady_state_error_deg', v)), ['0.001', '0.000', '1.235']);
  assert.equal(fixed(-0.0004, 3), '0.000', 'no minus zero');
  assert.equal(fmtQuantity(12.345, '%'), '12.3');
  assert.equal(fmtQuantity(0.00012, 's'), '0.000');
  assert.equal(fmtQuantity(40.256, 'psi'), '40.26');
  assert.deepEqual([1.644e-4, 2.1e-6].map((v) => fmtQuantity(v, 'm³')), ['1.644e-4', '2.100e-6']);
  // Every metric of one unit is written the same way.
  const bySample = new Map();
  for (const [key, [, unit]] of Object.entries(METRICS)) {
    if (typeof unit !== 'string' || !unit) continue;
    const text = fmtMetric(key, 0.123456);
    assert.equal(text, bySample.get(unit) ?? text, `${key} is written like the other ${unit} metrics`);
    bySample.set(unit, text);
  }
  assert.deepEqual([65, 1000, 0.7, 123.456, 0.000123].map(fmtGain), ['65', '1000', '0.7', '123.5', '0.000123']);
  assert.equal(describeExperiment({ reference: { kind: 'sine' }, controller: { kind: 'pi_ff', kfv: 0.7 } }), 'sine · pi_ff Kfv 0.7');
});

test('the two Kd of a free vibration say which formula each is', () => {
  const kd = metricLabel('kd_nm_per_rad', IDENTIFICATION);
  const report = metricLabel('kd_report_formula_nm_per_rad', IDENTIFICATION);
  assert.notEqual(kd, report);
  assert.match(kd, /^Kd = J·ωn² .*\(N·m\/rad\)$/);
  assert.match(report, /^Kd = 4π²J\/T² \(report's formula/);
});

test('the runs list\'s headline metric: labelled with its unit, and sorted without mixing units', () => {
  const step = (id, overshoot) => ({ id, reference_kind: 'step', metrics: { overshoot_pct: overshoot, rise_time_s: 0.1 } });
  const sine = (id, rms) => ({ id, reference_kind: 'sine', metrics: { rms_error_deg: rms } });
  const free = { id: 9, reference_kind: 'free_vibration', metrics: {}, identification: { kd_nm_per_rad: 82.2 } };
  assert.deepEqual(headline(step(1, 12.3)), ['overshoot_pct', 12.3]);
  assert.equal(headlineText(headline(step(1, 12.34))), 'Overshoot 12.3 %');
  assert.equal(headlineText(headline(sine(2, 0.3941))), 'RMS error 0.394 °');
  assert.equal(headlineText(headline(free)), 'Kd 82.20 N·m/rad');
  assert.equal(headlineText(null), '–');
  // 2 % overshoot and 3° of error never interleave, whichever way the values sort.
  const runs = [sine(1, 3), step(2, 2), sine(3, 0.5), step(4, 30), free, { id: 10, reference_kind: 'static', metrics: {} }];
  const order = (ascending) => [...runs].sort((a, b) => compareHeadlines(a, b, ascending)).map((r) => r.id);
  assert.deepEqual(order(true), [2, 4, 3, 1, 9, 10]);
  assert.deepEqual(order(false), [4, 2, 1, 3, 9, 10]);
});
