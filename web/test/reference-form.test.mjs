// reference-form.js: a reference kind's fields as the console's form shows them, reading a typed
// value against the schema's bounds, and building the reference the API takes.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import { referenceKind } from '../static/js/contract.js';
import { boundError, buildReference, decodeForm, encodeForm, formFields, kindInfo, kindOptionText, readField, savedFormKey } from '../static/js/reference-form.js';

const DOC = JSON.parse(readFileSync(new URL('./openapi-fixture.json', import.meta.url), 'utf8'));

test('a known kind: labels, units and starting values from labels.js, bounds from the schema', () => {
  const fields = formFields(referenceKind(DOC, 'sine'), { maxAngleDeg: 15 });
  assert.deepEqual(fields.map((f) => [f.name, f.label, f.unit, f.value, f.min, f.max, f.exclusiveMin]), [
    ['amplitude_deg', 'Amplitude', '°', '5', -15, 15, null],
    ['period_s', 'Period', 's', '2', null, 3600, 0],
    ['offset_deg', 'Offset', '°', '0', -15, 15, null],
  ]);
  assert.deepEqual(kindInfo('sine'), { kind: 'sine', label: 'Sine', duration: 6, openLoop: false });
  assert.equal(kindOptionText('static'), 'Static staircase (open loop)');
});

test('a kind new in rt-core shows by its names, with the units its suffixes say', () => {
  const fields = formFields(referenceKind(DOC, 'wobble'));
  assert.deepEqual(fields.map((f) => [f.name, f.label, f.unit, f.value, f.required]),
    [['wobble_hz', 'wobble_hz', 'Hz', '', true], ['depth_psi', 'depth_psi', 'psi', '', false]]);
  assert.deepEqual(kindInfo('wobble'), { kind: 'wobble', label: 'wobble', duration: 3, openLoop: false });
  assert.equal(kindOptionText('wobble'), 'wobble');
});

test('per-kind overrides: the ramp\'s amplitude is its final angle', () => {
  const ramp = { kind: 'ramp', fields: [{ name: 'amplitude_deg', type: 'number', unit: '°', required: true, min: null, max: null, exclusiveMin: null, exclusiveMax: null, values: [] }] };
  assert.equal(formFields(ramp)[0].label, 'Final angle');
});

test('readField: blank, required, not a number, bounds', () => {
  const period = { name: 'period_s', type: 'number', required: true, min: null, max: 3600, exclusiveMin: 0, exclusiveMax: null };
  assert.deepEqual(readField(period, ' 2.5 '), [2.5, null]);
  assert.deepEqual(readField(period, ''), [null, 'required']);
  assert.deepEqual(readField({ ...period, required: false }, '  '), [null, null]);
  assert.deepEqual(readField(period, '6.5.5'), [null, 'not a number']);
  assert.deepEqual(readField(period, '0'), [null, 'more than 0']);
  assert.deepEqual(readField(period, '3601'), [null, 'at most 3600']);
  const gain = { name: 'kp', type: 'number', required: true, min: 0, max: 100000, exclusiveMin: null, exclusiveMax: null };
  assert.deepEqual(readField(gain, '-5'), [null, 'at least 0']);
  assert.equal(boundError({ type: 'number', exclusiveMax: 1 }, 1), 'less than 1');
  assert.equal(boundError({ type: 'integer' }, 1.5), 'a whole number');
  assert.equal(boundError({ type: 'number' }, 1e9), null);
});

test('readField: lists and enums', () => {
  const steps = formFields(referenceKind(DOC, 'static'))[0];
  assert.equal(steps.type, 'list');
  assert.equal(steps.value, '-4, -2, 2, 4');
  assert.deepEqual(readField(steps, '-4, 2'), [[-4, 2], null]);
  assert.deepEqual(readField(steps, '1, x'), [null, 'numbers separated by commas']);
  assert.deepEqual(readField(steps, '1,2,3,4'), [null, 'at most 3 values']);
  assert.deepEqual(readField({ ...steps, min: 0 }, '1, -1'), [null, 'each at least 0']);
  const against = { name: 'error_against', type: 'enum', values: ['raw', 'filtered'], required: false };
  assert.deepEqual(readField(against, 'raw'), ['raw', null]);
  assert.deepEqual(readField(against, 'both'), [null, 'one of raw, filtered']);
});

test('buildReference: the API\'s reference, optional blanks left out, every error named', () => {
  const fields = formFields(referenceKind(DOC, 'sine'));
  assert.deepEqual(buildReference('sine', fields, { amplitude_deg: '5', period_s: '2', offset_deg: '' }),
    { reference: { kind: 'sine', amplitude_deg: 5, period_s: 2 }, errors: {} });
  assert.deepEqual(buildReference('sine', fields, { amplitude_deg: '50', period_s: '0', offset_deg: '1' }),
    { reference: null, errors: { amplitude_deg: 'at most 20', period_s: 'more than 0' } });
  const wobble = formFields(referenceKind(DOC, 'wobble'));
  assert.deepEqual(buildReference('wobble', wobble, { wobble_hz: '1', depth_psi: '2' }).reference, { kind: 'wobble', wobble_hz: 1, depth_psi: 2 });
});

test('the kept form: one key per user and rig, and back as it was typed', () => {
  assert.notEqual(savedFormKey('tech', 'sim'), savedFormKey('alice', 'sim'));
  assert.notEqual(savedFormKey('tech', 'sim'), savedFormKey('tech', 'bench'));
  // A name with a dot cannot make two users' keys meet.
  assert.notEqual(savedFormKey('a.b', 'c'), savedFormKey('a', 'b.c'));
  const state = {
    reference: { kind: 'sine', fields: { amplitude_deg: '5', period_s: '12', offset_deg: '' } },
    duration: '24',
    controller: { kind: 'pi', gains: { kp: '80', ki: 'x' } },
  };
  const known = { kinds: ['step', 'sine'], laws: ['pi', 'pi_ff'] };
  assert.deepEqual(decodeForm(encodeForm(state), known), state);
});

test('the kept form: nothing, garbage, another version or a kind the contract lost restore nothing', () => {
  const known = { kinds: ['step', 'sine'], laws: ['pi'] };
  const state = { reference: { kind: 'sine', fields: { period_s: '12' } }, duration: '6', controller: { kind: 'pi', gains: { kp: '80' } } };
  assert.equal(decodeForm(null, known), null);
  assert.equal(decodeForm('{not json', known), null);
  assert.equal(decodeForm(JSON.stringify({ ...state, version: 2 }), known), null);
  assert.equal(decodeForm(encodeForm({ ...state, reference: { kind: 'wobble', fields: {} } }), known), null);
  assert.equal(decodeForm(encodeForm({ ...state, controller: { kind: 'pi_ff', gains: {} } }), known), null);
  assert.equal(decodeForm(encodeForm({ ...state, controller: { kind: 'pi', gains: { kp: 80 } } }), known), null);
  assert.equal(decodeForm(encodeForm({ ...state, duration: 6 }), known), null);
});
