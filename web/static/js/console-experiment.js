// The console's experiment form: the reference-kind select and each kind's fields, built from the
// API's contract (`ReferenceSpec`, with labels and starting values from labels.js), the duration,
// and the experiment read from the form with every invalid field marked.

import { $, el, setInvalid } from './common.js';
import { objectFields, referenceKinds } from './contract.js';
import { buildReference, decodeForm, encodeForm, formFields, kindInfo, kindOptionText, readField, savedFormKey } from './reference-form.js';
import { gainsState, lawKinds, readController, restoreGains } from './console-gains.js';
import { maxAngleDeg, rig } from './console-rig.js';

/** The contract's reference kinds by name, and the duration's field (its bounds). */
const form = { kinds: {}, duration: null, fields: [] };

/** Fills the reference-kind select from the contract's document. */
export function buildExperimentForm(doc, onChange) {
  form.kinds = Object.fromEntries(referenceKinds(doc).map((k) => [k.kind, k]));
  form.duration = objectFields(doc, 'ExperimentSpec').find((f) => f.name === 'duration_s') || null;
  form.onChange = onChange;
  $('#ref-kind').replaceChildren(...Object.keys(form.kinds).map((kind) => el('option', { value: kind }, kindOptionText(kind))));
}

/** The chosen reference kind. */
export function referenceKind() {
  return $('#ref-kind').value;
}

/** Whether the chosen kind runs open loop (no controller). */
export function openLoop() {
  return kindInfo(referenceKind()).openLoop;
}

/** Shows the chosen kind's fields, at their starting values, and its usual duration. */
export function buildReferenceFields() {
  const kind = referenceKind();
  const variant = form.kinds[kind];
  const box = $('#ref-params');
  box.replaceChildren();
  form.fields = variant ? formFields(variant, { maxAngleDeg: maxAngleDeg() }) : [];
  for (const f of form.fields) {
    const id = `r-${f.name}`;
    const input = f.type === 'enum'
      ? el('select', { id, name: f.name }, ...f.values.map((v) => el('option', { value: v, selected: v === f.value }, v)))
      : el('input', { id, name: f.name, type: 'text', value: f.value, autocomplete: 'off', required: f.required,
        inputmode: f.type === 'list' ? null : 'decimal', min: f.type === 'list' ? null : f.min, max: f.type === 'list' ? null : f.max,
        title: f.description || null });
    input.addEventListener('input', () => form.onChange && form.onChange());
    const unit = f.unit ? el('span', { class: 'unit' }, f.unit) : null;
    box.append(el('div', { class: 'field', 'data-field': f.name }, el('label', { for: id }, `${f.label} `, unit),
      input, el('span', { class: 'invalid', id: `${id}-error`, 'aria-live': 'polite' })));
  }
  $('#duration').value = kindInfo(kind).duration;
  $('#controller-form').classList.toggle('muted', kindInfo(kind).openLoop);
}

/** The reference as the API takes it, or null with the inputs marked. */
export function readReference() {
  const texts = Object.fromEntries(form.fields.map((f) => [f.name, $(`#r-${f.name}`).value]));
  const { reference, errors } = buildReference(referenceKind(), form.fields, texts);
  for (const f of form.fields) setInvalid($(`#r-${f.name}`), errors[f.name] || null);
  return reference;
}

/** The duration, or null with the input marked. */
function readDuration() {
  const input = $('#duration');
  const field = form.duration || { name: 'duration_s', type: 'number', min: null, max: null, exclusiveMin: 0, exclusiveMax: null };
  const [value, error] = readField({ ...field, required: true }, input.value);
  setInvalid(input, error);
  return [value, error];
}

/** The experiment as the API takes it (reference, duration and, closed loop, the controller), or null. */
export function readExperiment() {
  const reference = readReference();
  const [duration, error] = readDuration();
  const open = openLoop();
  const controller = open ? undefined : readController();
  if (!reference || error || (!open && !controller)) return null;
  const body = { reference, duration_s: duration };
  if (controller) body.controller = controller;
  return body;
}

/** Where this user's form for the selected rig is kept, or null (no user or rig yet). */
function formKey() {
  const user = document.getElementById('who')?.dataset.user;
  return user && rig.name ? savedFormKey(user, rig.name) : null;
}

/** Keeps the form (reference, duration, law and gains) for this user and rig, as typed. */
export function keepForm() {
  const key = formKey();
  if (!key) return;
  const fields = Object.fromEntries(form.fields.map((f) => [f.name, $(`#r-${f.name}`).value]));
  const state = { reference: { kind: referenceKind(), fields }, duration: $('#duration').value, controller: gainsState() };
  try { localStorage.setItem(key, encodeForm(state)); } catch { /* storage full or off: the form still works */ }
}

/**
 * Puts back the form this user last left on the selected rig: true if there was one (the caller
 * then does not load the report's table over it), false to start from the report's.
 */
export function restoreForm() {
  const key = formKey();
  let text = null;
  try { text = key && localStorage.getItem(key); } catch { text = null; }
  const saved = text && decodeForm(text, { kinds: Object.keys(form.kinds), laws: lawKinds() });
  if (!saved) return false;
  $('#ref-kind').value = saved.reference.kind;
  buildReferenceFields();
  for (const f of form.fields) {
    const typed = saved.reference.fields[f.name];
    if (typed !== undefined) $(`#r-${f.name}`).value = typed;
  }
  $('#duration').value = saved.duration;
  restoreGains(saved.controller);
  return true;
}
