// contract.js: the accessors over the OpenAPI document, on a small fixture and, when the cargo test
// `web_unit` passes one (MUSCLE_LAB_OPENAPI), on the real server's document.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { readFileSync } from 'node:fs';
import {
  schema, resolve, enumValues, unitFromName, field, variants, referenceKinds, referenceKind, controlLaws, lawGains,
  objectFields, runFilters,
} from '../static/js/contract.js';
import { formFields, kindInfo } from '../static/js/reference-form.js';

/** A small document in the shape the server generates, with a kind (`wobble`) the console has no labels for. */
const DOC = JSON.parse(readFileSync(new URL('./openapi-fixture.json', import.meta.url), 'utf8'));

test('enumValues reads an enum, a nullable one and nothing', () => {
  assert.deepEqual(enumValues(DOC, 'RunStatus'), ['queued', 'running', 'completed', 'tripped']);
  assert.deepEqual(enumValues(DOC, 'RunEnd'), ['queued', 'running', 'completed', 'tripped']);
  assert.deepEqual(enumValues(DOC, 'NoSuchSchema'), []);
  assert.deepEqual(enumValues(null, 'Role'), []);
  assert.deepEqual(enumValues(DOC, 'ReferenceSpec'), []);
});

test('schema and resolve follow $refs', () => {
  assert.equal(schema(DOC, 'Role').enum.length, 3);
  assert.deepEqual(resolve(DOC, { $ref: '#/components/schemas/Role' }), schema(DOC, 'Role'));
  const dangling = { $ref: '#/components/schemas/Gone' };
  assert.equal(resolve(DOC, dangling), dangling);
});

test('units come from the name suffix', () => {
  assert.equal(unitFromName('amplitude_deg'), '°');
  assert.equal(unitFromName('slope_deg_per_s'), '°/s');
  assert.equal(unitFromName('period_s'), 's');
  assert.equal(unitFromName('dp_psi'), 'psi');
  assert.equal(unitFromName('f0_hz'), 'Hz');
  assert.equal(unitFromName('overshoot_pct'), '%');
  assert.equal(unitFromName('kc_m3'), 'm³');
  assert.equal(unitFromName('kp'), '');
  assert.equal(unitFromName('_s'), '', 'a bare suffix is no unit');
});

test('field reads type, bounds, required and description', () => {
  const f = field(DOC, 'period_s', { type: 'number', exclusiveMinimum: 0, maximum: 3600 }, true);
  assert.deepEqual({ ...f }, {
    name: 'period_s', type: 'number', unit: 's', required: true, description: '', min: null, max: 3600,
    exclusiveMin: 0, exclusiveMax: null, minItems: null, maxItems: null, values: [],
  });
  assert.equal(field(DOC, 'x', { type: ['number', 'null'] }, false).type, 'number');
  assert.equal(field(DOC, 'n', { type: 'integer', minimum: 1 }, false).min, 1);
  const e = field(DOC, 'error_against', { $ref: '#/components/schemas/ErrorAgainst' }, false);
  assert.equal(e.type, 'enum');
  assert.deepEqual(e.values, ['raw', 'filtered']);
  const list = field(DOC, 'dp_psi', { type: 'array', items: { type: 'number', minimum: -10 }, minItems: 1 }, true);
  assert.equal(list.type, 'list');
  assert.equal(list.min, -10, 'a list has its items\' bounds');
  assert.equal(list.minItems, 1);
});

test('reference kinds, each with its fields, required ones first in their declared order', () => {
  const kinds = referenceKinds(DOC);
  assert.deepEqual(kinds.map((k) => k.kind), ['sine', 'static', 'wobble']);
  assert.deepEqual(kinds[0].fields.map((f) => [f.name, f.required]),
    [['amplitude_deg', true], ['period_s', true], ['offset_deg', false]]);
  assert.equal(kinds[1].description, 'A staircase.');
  assert.equal(kinds[1].fields[0].maxItems, 3);
  const wobble = referenceKind(DOC, 'wobble');
  assert.deepEqual(wobble.fields.map((f) => [f.name, f.unit, f.min, f.max]), [['wobble_hz', 'Hz', 0.5, 5], ['depth_psi', 'psi', 0, null]]);
  assert.equal(wobble.fields[1].description, 'Defaults to 1 psi.');
  assert.equal(referenceKind(DOC, 'nope'), null);
  assert.deepEqual(variants(DOC, 'Role'), [], 'an enum is no union');
});

test('control laws and their gains', () => {
  assert.deepEqual(lawGains(DOC), { pi: ['ki', 'kp'], pi_ff: ['kp', 'lpf_tau_s'] }, 'in the document\'s order');
  const [, ff] = controlLaws(DOC);
  assert.deepEqual(ff.options.map((o) => [o.name, o.values]), [['error_against', ['raw', 'filtered']]]);
  assert.equal(ff.gains.find((g) => g.name === 'lpf_tau_s').min, 0.001);
});

test('objectFields lists an object schema\'s properties', () => {
  assert.deepEqual(objectFields(DOC, 'ExperimentSpec').map((f) => [f.name, f.exclusiveMin, f.max]), [['duration_s', 0, 3600]]);
  assert.deepEqual(objectFields(DOC, 'Nope'), []);
});

test('the runs page filters are exactly what the contract allows', () => {
  assert.deepEqual(runFilters(DOC), {
    muscle: ['rub-125', 'am-02'],
    controller: ['pi', 'pi_ff', 'none'],
    reference: ['sine', 'static', 'wobble'],
    status: ['queued', 'running', 'completed', 'tripped'],
  });
});

// The real document, written by tests/tests/web_unit.rs from a running server.
const real = process.env.MUSCLE_LAB_OPENAPI ? JSON.parse(readFileSync(process.env.MUSCLE_LAB_OPENAPI, 'utf8')) : null;

test('the real document: every reference kind has a tag, fields with units, and a form', { skip: !real && 'MUSCLE_LAB_OPENAPI not set' }, () => {
  const kinds = referenceKinds(real);
  assert.ok(kinds.length >= 7, `${kinds.length} kinds`);
  assert.equal(kinds.length, schema(real, 'ReferenceSpec').oneOf.length, 'every variant is read');
  for (const k of ['step', 'sine', 'ramp', 'square', 'chirp', 'free_vibration', 'static']) assert.ok(referenceKind(real, k), k);
  for (const kind of kinds) {
    assert.ok(kind.fields.length >= 1, kind.kind);
    for (const f of formFields(kind)) {
      assert.ok(f.label, `${kind.kind}.${f.name} has a label`);
      assert.ok(['number', 'list', 'integer', 'enum'].includes(f.type), `${kind.kind}.${f.name}: ${f.type}`);
    }
  }
  assert.equal(kindInfo('free_vibration').openLoop, true);
  assert.ok(referenceKind(real, 'sine').fields.find((f) => f.name === 'period_s').exclusiveMin === 0);
});

test('the real document: filters, laws, roles and reasons', { skip: !real && 'MUSCLE_LAB_OPENAPI not set' }, () => {
  const filters = runFilters(real);
  assert.ok(!filters.status.includes('failed'), 'failed is not a RunStatus');
  assert.ok(filters.status.includes('completed') && filters.status.includes('interrupted'));
  assert.deepEqual(filters.muscle, enumValues(real, 'MuscleId'));
  assert.deepEqual(Object.fromEntries(Object.entries(lawGains(real)).map(([k, v]) => [k, [...v].sort()])),
    { pi: ['ki', 'kp'], pi_ff: ['kfp', 'kfv', 'ki', 'kp', 'lpf_tau_s'] });
  assert.deepEqual(enumValues(real, 'Role'), ['viewer', 'operator', 'admin']);
  assert.ok(enumValues(real, 'Reason').includes('small_phase_margin'));
});
