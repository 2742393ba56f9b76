// The console's controller form: the law select and one input per gain, built from the API's
// contract (`ControllerSpec`: each law's gains with their bounds, and its options such as
// `error_against`); the report's tables loaded into it; the controller read from it.

import { $, $$, el, toast, tableGains, setInvalid } from './common.js';
import { controlLaws } from './contract.js';
import { inReadingOrder, labelOf, LABELS } from './labels.js';
import { formFields, readField } from './reference-form.js';

/** The laws by kind: `{kind, gains, options}` with the form's fields (label, unit, bounds). */
let laws = {};

/** A label for a gain: `Kp` is written K with a subscript p, as the report does. */
function gainLabel(text) {
  const m = /^K(\w+)$/.exec(text);
  return m ? [document.createTextNode('K'), el('sub', {}, m[1])] : [text];
}

/** Builds the law select and every law's fields from the contract's document. */
export function buildControllerForm(doc) {
  laws = Object.fromEntries(controlLaws(doc).map((law) => {
    const fields = formFields({ kind: law.kind, fields: [...law.gains, ...law.options] });
    const order = inReadingOrder(fields.map((f) => f.name));
    return [law.kind, { ...law, fields: order.map((n) => fields.find((f) => f.name === n)) }];
  }));
  $('#controller-kind').replaceChildren(...Object.keys(laws).map((kind) => {
    const table = (LABELS[kind] || {}).table;
    return el('option', { value: kind }, table ? `${labelOf(kind)} (Table ${table})` : labelOf(kind));
  }));
  // One input per field name, shown for the laws that have it.
  const byName = new Map();
  for (const law of Object.values(laws)) {
    for (const f of law.fields) {
      if (!byName.has(f.name)) byName.set(f.name, { field: f, laws: [] });
      byName.get(f.name).laws.push(law.kind);
    }
  }
  const box = $('#gain-fields');
  box.replaceChildren(...[...byName.values()].map(({ field: f, laws: own }) => {
    const id = `g-${f.name}`;
    const input = f.type === 'enum'
      ? el('select', { id, name: f.name }, ...f.values.map((v) => el('option', { value: v, selected: v === f.value }, labelOf(v))))
      : el('input', { id, name: f.name, type: 'text', inputmode: 'decimal', autocomplete: 'off', required: true, min: f.min, max: f.max });
    const unit = f.unit ? el('span', { class: 'unit' }, f.unit) : null;
    return el('div', { class: 'field', 'data-laws': own.join(' ') }, el('label', { for: id }, ...gainLabel(f.label), ' ', unit),
      input, f.type === 'enum' ? null : el('span', { class: 'invalid', id: `${id}-error`, 'aria-live': 'polite' }));
  }));
}

/** The chosen law's kind. */
export function controllerKind() {
  return $('#controller-kind').value;
}

/** Shows the chosen law's fields only. */
export function showGainFields() {
  const kind = controllerKind();
  $$('#gain-fields .field').forEach((f) => { f.hidden = !f.dataset.laws.split(' ').includes(kind); });
}

/** Loads Table 4.1 (`pi`) or 4.2 (`pi_ff`) of `preset` into the form. */
export function loadTable(table, preset) {
  if (!preset) return;
  const kind = Object.keys(laws).find((k) => (LABELS[k] || {}).table === table);
  if (!kind) return;
  $('#controller-kind').value = kind;
  for (const [name, value] of Object.entries(tableGains(preset, kind))) {
    const input = $(`#g-${name}`);
    if (input) input.value = value;
  }
  showGainFields();
  toast(`Table ${table} gains for ${preset.id.toUpperCase()} loaded`);
}

/** The law's kinds the form offers. */
export function lawKinds() {
  return Object.keys(laws);
}

/** The chosen law and its gains' text as typed, to keep (`{kind, gains: {name: text}}`). */
export function gainsState() {
  const kind = controllerKind();
  const gains = {};
  for (const f of (laws[kind] || { fields: [] }).fields) gains[f.name] = $(`#g-${f.name}`).value;
  return { kind, gains };
}

/** Puts a kept law and its gains back into the form (gains the law no longer has are ignored). */
export function restoreGains({ kind, gains }) {
  if (!laws[kind]) return;
  $('#controller-kind').value = kind;
  for (const f of laws[kind].fields) {
    const input = $(`#g-${f.name}`);
    if (input && gains[f.name] !== undefined) input.value = gains[f.name];
  }
  showGainFields();
}

/** The controller as the API takes it, or null with the inputs marked when one is invalid. */
export function readController() {
  const kind = controllerKind();
  const law = laws[kind];
  if (!law) return null;
  const spec = { kind };
  let ok = true;
  for (const f of law.fields) {
    const input = $(`#g-${f.name}`);
    // A gain left blank would take the table's on the server; the form always says which.
    const [value, error] = readField({ ...f, required: f.type !== 'enum' }, input.value);
    if (f.type !== 'enum') setInvalid(input, error);
    if (error) ok = false; else if (value !== null) spec[f.name] = value;
  }
  return ok ? spec : null;
}
