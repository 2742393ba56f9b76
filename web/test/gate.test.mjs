// Unit tests of js/gate.js: when the one confirmation gate asks, what it says, and which reasons a
// click acknowledges.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { gateOf } from '../static/js/gate.js';

const check = (verdict, reasons = []) => ({ verdict, reasons, gain_margin_db: 3, phase_margin_deg: 20, sensitivity_peak: 2.5 });

test('ok and caution pass without asking', () => {
  const gate = gateOf([{ label: 'kp 40', result: check('ok') }, { label: 'kp 80', result: check('caution', ['small_gain_margin']) }]);
  assert.equal(gate.ask, false);
  assert.deepEqual(gate.reasons, []);
});

test('one unsafe experiment: its verdict and reasons, as the console words them', () => {
  const gate = gateOf([{ label: 'these gains', result: check('unsafe', ['unstable_linear']) }]);
  assert.equal(gate.ask, true);
  assert.ok(gate.text.startsWith('Unsafe: the linearized loop is unstable.'), gate.text);
  assert.deepEqual(gate.reasons, ['unstable_linear']);
});

test('a sweep names each point that is not safe, and a point not checked asks too', () => {
  const gate = gateOf([
    { label: 'kp 40', result: check('ok') },
    { label: 'kp 1500', result: check('unsafe', ['unstable_linear', 'sustained_oscillation']) },
    { label: 'kp 2000', result: null },
  ]);
  assert.equal(gate.ask, true);
  assert.ok(gate.text.startsWith('2 of 3 experiments are not safe to run.'), gate.text);
  assert.ok(gate.text.includes('kp 1500: Unsafe') && gate.text.includes('kp 2000: The stability check could not run'), gate.text);
  assert.deepEqual(gate.reasons, ['unstable_linear', 'sustained_oscillation']);
});
