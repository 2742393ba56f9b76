// The experiment form's logic, without a DOM: a reference kind's fields as the form shows them
// (from the contract's schema, with labels and starting values from labels.js), reading a typed
// value against the schema's bounds, and building the reference the API takes from the form's text.

import { LABELS, labelOf, unitOf } from './labels.js';

/** What the form needs of a kind beyond its fields: `{kind, label, duration, openLoop}`. */
export function kindInfo(kind) {
  const entry = LABELS[kind] || {};
  return { kind, label: labelOf(kind), duration: entry.duration ?? 3, openLoop: !!entry.openLoop };
}

/** The `<option>` text of a kind: its label, saying so when it runs open loop. */
export function kindOptionText(kind) {
  const info = kindInfo(kind);
  return info.openLoop ? `${info.label} (open loop)` : info.label;
}

/**
 * A reference kind's fields (a variant of `contract.referenceKinds`) as the form shows them: each
 * field of the schema with `label`, `unit` and `value` (the starting text). An angle the schema
 * leaves unbounded (a `_deg` field) is bounded by the rig's envelope, ±`maxAngleDeg`, as the
 * server checks it.
 */
export function formFields(variant, { maxAngleDeg = 20 } = {}) {
  const overrides = (LABELS[variant.kind] || {}).fields || {};
  return variant.fields.map((f) => {
    const own = overrides[f.name] || {};
    const shared = LABELS[f.name] || {};
    const angle = f.unit === '°' && f.type === 'number' && f.min === null && f.max === null
      && f.exclusiveMin === null && f.exclusiveMax === null;
    let value = own.value ?? shared.value;
    if (value === undefined) value = f.type === 'enum' ? f.values[0] : '';
    return {
      ...f,
      label: own.label || labelOf(f.name),
      unit: own.unit !== undefined ? own.unit : unitOf(f.name),
      value: String(value),
      min: angle ? -maxAngleDeg : f.min,
      max: angle ? maxAngleDeg : f.max,
    };
  });
}

/** A number checked against a field's bounds: an error message, or null. */
export function boundError(field, value) {
  if (field.type === 'integer' && !Number.isInteger(value)) return 'a whole number';
  if (field.min !== null && field.min !== undefined && value < field.min) return `at least ${field.min}`;
  if (field.exclusiveMin !== null && field.exclusiveMin !== undefined && value <= field.exclusiveMin) return `more than ${field.exclusiveMin}`;
  if (field.max !== null && field.max !== undefined && value > field.max) return `at most ${field.max}`;
  if (field.exclusiveMax !== null && field.exclusiveMax !== undefined && value >= field.exclusiveMax) return `less than ${field.exclusiveMax}`;
  return null;
}

/**
 * Reads a field's text: `[value, error]`. Blank is null (an error when the field is required);
 * a list is numbers separated by commas, within the item bounds; an enum one of its values.
 */
export function readField(field, text) {
  const raw = String(text ?? '').trim();
  if (raw === '') return [null, field.required ? 'required' : null];
  if (field.type === 'list') {
    const values = raw.split(',').map((s) => s.trim()).filter(Boolean).map(Number);
    if (!values.length || values.some((v) => !Number.isFinite(v))) return [null, 'numbers separated by commas'];
    if (field.minItems !== null && field.minItems !== undefined && values.length < field.minItems) return [null, `at least ${field.minItems} values`];
    if (field.maxItems !== null && field.maxItems !== undefined && values.length > field.maxItems) return [null, `at most ${field.maxItems} values`];
    for (const v of values) { const e = boundError(field, v); if (e) return [null, `each ${e}`]; }
    return [values, null];
  }
  if (field.type === 'enum') return field.values.includes(raw) ? [raw, null] : [null, `one of ${field.values.join(', ')}`];
  if (field.type === 'string') return [raw, null];
  if (field.type === 'boolean') return raw === 'true' || raw === 'false' ? [raw === 'true', null] : [null, 'true or false'];
  const value = Number(raw);
  if (!Number.isFinite(value)) return [null, 'not a number'];
  const error = boundError(field, value);
  return error ? [null, error] : [value, null];
}

/**
 * The reference the API takes from the form's text (`texts`: field name → text):
 * `{reference, errors}`, `reference` null when any field is wrong (`errors`: name → message).
 * Blank optional fields are left out (the server takes its default).
 */
export function buildReference(kind, fields, texts) {
  const reference = { kind };
  const errors = {};
  for (const f of fields) {
    const [value, error] = readField(f, texts[f.name]);
    if (error) errors[f.name] = error;
    else if (value !== null) reference[f.name] = value;
  }
  return { reference: Object.keys(errors).length ? null : reference, errors };
}

/**
 * Where a user's form for a rig is kept (`localStorage`): one entry per signed-in user and rig, so
 * what one technician set up on one rig is never another's starting point.
 */
export function savedFormKey(user, rigName) {
  // JSON, not a separator: no user or rig name (dots and all) can make two keys meet.
  return `muscle-lab.form.v1.${JSON.stringify([user, rigName])}`;
}

/**
 * The form as text to keep: `{reference: {kind, fields: {name: text}}, duration, controller:
 * {kind, gains: {name: text}}}`. The inputs' text is kept as typed (not the values read), so a
 * field left invalid comes back as it was and is marked again.
 */
export function encodeForm(state) {
  return JSON.stringify({ version: 1, ...state });
}

/** A map of names to text, or null when it is not one. */
function texts(value) {
  if (!value || typeof value !== 'object' || Array.isArray(value)) return null;
  const entries = Object.entries(value);
  return entries.every(([, v]) => typeof v === 'string') ? Object.fromEntries(entries) : null;
}

/**
 * The kept text back into the form's state, or null when there is none to restore: nothing kept,
 * text that does not parse, another version, or a reference kind (`kinds`) or law (`laws`) the
 * contract no longer has. Field names the kind no longer has are the caller's to ignore.
 */
export function decodeForm(text, { kinds, laws }) {
  let saved;
  try { saved = JSON.parse(text ?? ''); } catch { return null; }
  if (!saved || saved.version !== 1) return null;
  const { reference, controller, duration } = saved;
  if (!reference || !kinds.includes(reference.kind) || !texts(reference.fields)) return null;
  if (!controller || !laws.includes(controller.kind) || !texts(controller.gains)) return null;
  if (typeof duration !== 'string') return null;
  return {
    reference: { kind: reference.kind, fields: texts(reference.fields) },
    duration,
    controller: { kind: controller.kind, gains: texts(controller.gains) },
  };
}
