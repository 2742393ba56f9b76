// Shared by every page: the REST client, number formatting with units, small DOM helpers and the
// labels of metrics. Values arrive from the API in the report's units (degrees, psi, seconds).
// Importable without a DOM (node's tests): nothing here touches `document` until it is called.

import { contract, enumValues, unitFromName } from './contract.js';
import { labelOf, unitOf } from './labels.js';

/** An API error: the problem document's `detail`, and the offending `field` when it names one. */
class ApiProblem extends Error {
  constructor(status, problem) {
    super(problem.detail || problem.title || `HTTP ${status}`);
    this.status = status;
    this.field = problem.field || null;
    this.problem = problem;
  }
}

/** Calls `/api/v1{path}` with an optional JSON body; resolves to the parsed JSON or throws ApiProblem. */
export async function api(path, { method = 'GET', body } = {}) {
  const init = { method, headers: {} };
  if (body !== undefined) {
    init.headers['content-type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const response = await fetch(`/api/v1${path}`, init);
  const text = await response.text();
  let json = null;
  try { json = text ? JSON.parse(text) : null; } catch { json = { detail: text }; }
  if (response.status === 401 && location.pathname !== '/login') {
    // The session ended (signed out elsewhere, expired, or the user was disabled): sign in again.
    location.assign(`/login?next=${encodeURIComponent(location.pathname + location.search)}`);
  }
  if (!response.ok) throw new ApiProblem(response.status, json || {});
  return json;
}

/** Who is signed in: {name, role}, from the navigation bar (null on the sign-in page). */
export function me() {
  const who = document.getElementById('who');
  return who ? { name: who.dataset.user, role: who.dataset.role } : null;
}

/** The roles in the contract's order (`Role`: each may do everything the ones before it may). */
let roleOrder = null;

/** Loads what every page needs of the API's contract (the role order); resolves to the document. */
export async function ready() {
  const doc = await contract();
  roleOrder = enumValues(doc, 'Role');
  return doc;
}

/** Whether a user of role `held` has at least `role`, in the order `roles` (the contract's `Role`). */
export function roleAtLeast(roles, held, role) {
  const rank = roles.indexOf(held);
  return rank >= 0 && roles.indexOf(role) >= 0 && rank >= roles.indexOf(role);
}

/** Whether the signed-in user has at least `role` (the page awaited `ready()`). */
export function mayAct(role) {
  if (!roleOrder) throw new Error('mayAct before ready(): the role order comes from the contract');
  const who = me();
  return !!who && roleAtLeast(roleOrder, who.role, role);
}

/** A number with `digits` decimals, or an en dash when absent. */
export function fmt(value, digits = 3) {
  if (value === null || value === undefined || Number.isNaN(value)) return '–';
  if (typeof value !== 'number') return String(value);
  const magnitude = Math.abs(value);
  if (value !== 0 && (magnitude < 1e-4 || magnitude >= 1e6)) return value.toExponential(Math.max(2, digits - 1));
  if (value !== 0 && magnitude < 0.01) return value.toPrecision(Math.max(3, digits)); // Kc, θ/ΔP: keep their digits
  return value.toFixed(digits);
}

/** A number in `decimals` fixed decimals, never "-0.000" (a value that rounds to zero has no sign). */
export function fixed(value, decimals) {
  if (typeof value !== 'number' || Number.isNaN(value)) return fmt(value);
  const text = value.toFixed(decimals);
  return Number(text) === 0 ? (0).toFixed(decimals) : text;
}

/** A number in scientific notation with `digits` significant digits ("1.644e-4"). */
export function sci(value, digits) {
  if (typeof value !== 'number' || Number.isNaN(value)) return fmt(value);
  return value.toExponential(Math.max(0, digits - 1));
}

/**
 * How each quantity is written, by its unit: one style and precision each, wherever it shows, so
 * two values of one quantity never read differently (`0.000560` beside `-4.00e-5`). Angles to the
 * milli-degree (an encoder count is 0.036°), time to the millisecond, pressures to 0.01 psi; the
 * tiny identified constants (m³, rad/Pa) always in scientific notation.
 */
export const QUANTITY_FORMATS = {
  '°': { decimals: 3 }, s: { decimals: 3 }, '%': { decimals: 1 }, psi: { decimals: 2 }, Hz: { decimals: 2 },
  'rad/s': { decimals: 3 }, 'N·m/rad': { decimals: 2 }, 'N·m·s/rad': { decimals: 4 }, 'µs': { decimals: 0 },
  'm³': { sci: 4 }, 'rad/Pa': { sci: 4 }, '': { decimals: 3 },
};

/** A value of the quantity measured in `unit`, in that quantity's one style (3 decimals if unknown). */
export function fmtQuantity(value, unit) {
  const style = QUANTITY_FORMATS[unit] || QUANTITY_FORMATS[''];
  return style.sci ? sci(value, style.sci) : fixed(value, style.decimals);
}

/** A gain (psi/rad, psi·s/rad, …): plain decimals with at most 4 significant digits ("65", "1000", "0.7"). */
export function fmtGain(value) {
  if (typeof value !== 'number' || !Number.isFinite(value)) return fmt(value);
  return String(Number(value.toPrecision(4)));
}

/** Builds an element: `el('a', {href: '/x', class: 'y'}, 'text', child)`. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs)) {
    if (value === null || value === undefined || value === false) continue;
    if (key === 'class') node.className = value;
    else if (key === 'text') node.textContent = value;
    else if (key.startsWith('on')) node.addEventListener(key.slice(2), value);
    else node.setAttribute(key, value === true ? '' : value);
  }
  for (const child of children) {
    if (child === null || child === undefined) continue;
    node.append(child instanceof Node ? child : String(child));
  }
  return node;
}

export const $ = (selector, root = document) => root.querySelector(selector);
export const $$ = (selector, root = document) => [...root.querySelectorAll(selector)];

/** Shows a short message in the page's status area for a few seconds. */
export function toast(message, { error = false } = {}) {
  const box = $('#toast');
  if (!box) return;
  const p = el('p', { class: error ? 'error' : '' }, message);
  box.append(p);
  setTimeout(() => p.remove(), error ? 8000 : 4000);
}

/** A gain's (or any API name's) label and unit: `[label, unit]` (labels.js, else the name and its suffix's unit). */
export const gainLabel = (name) => [labelOf(name), unitOf(name)];

/** The report's gains for a law, by gain name: Table 4.1 (`pi`) or 4.2 (`pi_ff`) of a preset. */
export function tableGains(preset, kind) {
  const t = kind === 'pi' ? preset.pi : preset.feed_forward;
  const gains = { kp: t.kp_psi_per_rad, ki: t.ki_psi_per_rad_s };
  if (kind === 'pi_ff') Object.assign(gains, { kfp: t.kfp_psi_per_rad, kfv: t.kfv_psi_s_per_rad, lpf_tau_s: t.lpf_tau_s });
  return gains;
}

/** A description's reference in a few words: its kind, amplitude and period, and its duration ("step 5° · 3 s"). */
export function describeReference(spec) {
  if (!spec || !spec.reference) return '';
  const r = spec.reference;
  let text = r.kind;
  if (typeof r.amplitude_deg === 'number') text += ` ${fmt(r.amplitude_deg, 1)}°`;
  if (typeof r.period_s === 'number') text += ` / ${fmt(r.period_s, 2)} s`;
  return typeof spec.duration_s === 'number' ? `${text} · ${fmt(spec.duration_s, 1)} s` : text;
}

/** A description in a few words: its reference, its law and gains, what was acknowledged. */
export function describeExperiment(spec) {
  if (!spec) return '';
  const parts = [describeReference(spec)];
  const c = spec.controller;
  const gain = (name) => (typeof c[name] === 'number' ? ` ${name[0].toUpperCase()}${name.slice(1)} ${fmtGain(c[name])}` : '');
  parts.push(c ? `${c.kind}${['kp', 'ki', 'kfp', 'kfv'].map(gain).join('')}` : 'open loop');
  if ((spec.acknowledge || []).length) parts.push(`acknowledged: ${spec.acknowledge.join(', ')}`);
  return parts.filter(Boolean).join(' · ');
}

/** Metric names of the API → label and unit; the unit says how it is written (`QUANTITY_FORMATS`). */
export const METRICS = {
  delay_s: ['Delay', 's'],
  rise_time_s: ['Rise time', 's'],
  overshoot_pct: ['Overshoot', '%'],
  settling_time_s: ['Settling time', 's'],
  steady_state_error_deg: ['Steady-state error', '°'],
  settled: ['Settled', ''],
  sustained_oscillation: ['Sustained oscillation', ''],
  max_speed_rad_s: ['Max speed', 'rad/s'],
  max_error_deg: ['Max error', '°'],
  rms_error_deg: ['RMS error', '°'],
  phase_lag_s: ['Phase lag', 's'],
  amplitude_ratio: ['Amplitude ratio', ''],
  model_error_rms_deg: ['Model error (RMS, vs prediction)', '°'],
  overruns: ['Loop overruns', '', 0],
  worst_lateness_us: ['Worst tick lateness', 'µs'],
};

/**
 * Identification results of the API → label and unit. The two Kd are the spring stiffness from the
 * same free vibration by two formulas: J·ωn² with ωn the undamped natural frequency (from the damped
 * period T and ζ), and the report's 4π²J/T², which takes ωn as 2π/T.
 */
export const IDENTIFICATION = {
  kd_nm_per_rad: ['Kd = J·ωn² (undamped ωn)', 'N·m/rad'],
  c_nm_s_per_rad: ['c', 'N·m·s/rad'],
  kc_m3: ['Kc', 'm³'],
  theta_per_dp_rad_per_pa: ['θ/ΔP', 'rad/Pa'],
  period_s: ['Period', 's'],
  damping_ratio: ['Damping ratio ζ', '', 4],
  natural_frequency_hz: ['Natural frequency', 'Hz'],
  kd_report_formula_nm_per_rad: ['Kd = 4π²J/T² (report\'s formula, ωn ≈ 2π/T)', 'N·m/rad'],
};

/** The unit of a metric (its table's, else its name's suffix'). */
function metricUnit(key, table = METRICS) {
  return table[key] ? table[key][1] : unitFromName(key);
}

/** A metric's value in its quantity's one style (a count, such as overruns, as a whole number). */
export const fmtMetric = (key, value, table = METRICS) => {
  if (typeof value === 'boolean') return value ? 'yes' : 'no';
  if (value && typeof value === 'object' && 'frequency_hz' in value) {
    return `${fmtQuantity(value.amplitude_deg, '°')}° at ${fmtQuantity(value.frequency_hz, 'Hz')} Hz`;
  }
  const entry = table[key];
  if (entry && entry[2] !== undefined) return fixed(value, entry[2]);
  return fmtQuantity(value, metricUnit(key, table));
};

/**
 * How a step run settled, from its metrics: null when it does not apply, else 'settled',
 * 'unsettled' (did not settle within the run) or 'oscillating' (still swinging at its end).
 */
export function settling(metrics) {
  if (!metrics) return null;
  if (metrics.sustained_oscillation) return 'oscillating';
  if (metrics.settled === false) return 'unsettled';
  if (metrics.settled === true) return 'settled';
  return null;
}

/** A red "oscillating" or amber "did not settle" badge for a run whose step did not settle, else null. */
export function settleBadge(metrics) {
  const how = settling(metrics);
  if (how === 'oscillating') return el('span', { class: 'badge oscillating', title: `still oscillating: ${fmtMetric('sustained_oscillation', metrics.sustained_oscillation)}` }, 'oscillating');
  if (how === 'unsettled') return el('span', { class: 'badge unsettled' }, 'did not settle');
  return null;
}

/** A comma-separated text as a list of trimmed, non-empty items. */
export const splitList = (text) => text.split(',').map((s) => s.trim()).filter(Boolean);

/** Reads a comma-separated list of numbers; returns [values, error message]. */
export function readNumberList(input) {
  const values = splitList(input.value).map(Number);
  const bad = !values.length || values.some((v) => !Number.isFinite(v));
  return bad ? [null, 'numbers separated by commas'] : [values, null];
}

export function metricLabel(key, table = METRICS) {
  const entry = table[key];
  if (!entry) return key;
  return entry[1] ? `${entry[0]} (${entry[1]})` : entry[0];
}

/** Fills a `<tbody>` with one row per known metric: label, value. */
export function fillMetrics(tbody, metrics, table = METRICS, empty = 'none for this kind of run') {
  tbody.replaceChildren();
  const keys = Object.keys(metrics || {});
  if (!keys.length) {
    tbody.append(el('tr', {}, el('td', { colspan: 2, class: 'hint' }, empty)));
    return;
  }
  // In the table's order (the report's: delay, rise, overshoot, settling, steady-state error, then
  // tracking), then anything the table does not know.
  const ordered = [...Object.keys(table).filter((k) => keys.includes(k)), ...keys.filter((k) => !(k in table))];
  for (const key of ordered) {
    tbody.append(el('tr', { 'data-metric': key }, el('th', { scope: 'row' }, metricLabel(key, table)),
      el('td', { class: 'num' }, fmtMetric(key, metrics[key], table))));
  }
}

/** A status badge; a completed run that did not settle never gets the green one. */
export function badge(status, metrics) {
  const unsettled = status === 'completed' && ['unsettled', 'oscillating'].includes(settling(metrics));
  return el('span', { class: `badge ${unsettled ? 'completed-unsettled' : status}` }, status);
}

/** Replaces the badge with id `id` by one for `status`, saying `text`. */
export function setBadge(id, status, text = status, metrics = undefined) {
  const fresh = badge(status, metrics);
  fresh.id = id;
  fresh.textContent = text;
  document.getElementById(id).replaceWith(fresh);
}

/** Marks an input invalid (or valid with an empty message), next to its `#{id}-error` span. */
export function setInvalid(input, message) {
  input.setAttribute('aria-invalid', message ? 'true' : 'false');
  const span = document.getElementById(`${input.id}-error`);
  if (span) span.textContent = message || '';
  if (message) input.setAttribute('aria-describedby', `${input.id}-error`);
}

/** Reads a number input; returns [value, error message]. Honours min, max and required. */
export function readNumber(input) {
  // A number field the browser could not parse ("6.5.5") reads as empty: say so, never guess.
  if (input.validity && input.validity.badInput) return [null, 'not a number'];
  const raw = input.value.trim();
  if (raw === '') return [null, input.required ? 'required' : null];
  const value = Number(raw);
  if (!Number.isFinite(value)) return [null, 'not a number'];
  if (input.min !== '' && value < Number(input.min)) return [null, `at least ${input.min}`];
  if (input.max !== '' && value > Number(input.max)) return [null, `at most ${input.max}`];
  return [value, null];
}

/** The muscle presets (Tables 3.1-4.2), fetched once per page. */
let presetsPromise = null;
export function presets() {
  presetsPromise ||= api('/presets').then((body) => Object.fromEntries(body.presets.map((p) => [p.id, p])));
  return presetsPromise;
}

/** Sleeps `ms` milliseconds. */
export const sleep = (ms) => new Promise((resolve) => setTimeout(resolve, ms));

/** Polls a run until the archive has finished it (status no longer queued or running). */
export async function waitForRun(id, { timeoutMs = 600000, everyMs = 300 } = {}) {
  const deadline = Date.now() + timeoutMs;
  for (;;) {
    const run = await api(`/runs/${id}`);
    if (!['queued', 'running'].includes(run.status)) return run;
    if (Date.now() > deadline) throw new Error(`run ${id} still ${run.status}`);
    await sleep(everyMs);
  }
}

/**
 * A compared run's legend: its id, law and up to two of the gains it set, its reference with its
 * amplitude, and its muscle ("run 12 · pi kp 60 · step 5.0° · AM-02"), what tells overlaid runs apart.
 */
export function runLegend(run) {
  const spec = run.spec || {};
  const controller = spec.controller || {};
  const gains = Object.entries(controller).filter(([k, v]) => k !== 'kind' && typeof v === 'number').map(([k, v]) => `${k} ${v}`);
  const short = gains.slice(0, 2).join(' ') + (gains.length > 2 ? ' …' : '');
  const r = spec.reference || { kind: run.reference_kind };
  const angle = typeof r.amplitude_deg === 'number' ? r.amplitude_deg : r.initial_deg;
  const reference = `${r.kind || run.reference_kind || '?'}${typeof angle === 'number' ? ` ${fmt(angle, 1)}°` : ''}`;
  const muscle = (run.muscle || spec.muscle || '').toUpperCase();
  return [`run ${run.id}`, `${run.controller_kind || 'open loop'}${short ? ` ${short}` : ''}`, reference, muscle].filter(Boolean).join(' · ');
}

/** The one metric a runs-list row shows, by reference kind: `[key, value]` (a metric or an
 * identified parameter's name), or null. */
export function headline(run) {
  const m = run.metrics || {};
  const pick = (key) => (m[key] === undefined ? null : [key, m[key]]);
  const byKind = {
    step: ['overshoot_pct', 'rise_time_s'], ramp: ['max_error_deg'], sine: ['rms_error_deg', 'max_error_deg'],
    square: ['rms_error_deg'], chirp: ['rms_error_deg'], free_vibration: [], static: [],
  }[run.reference_kind] || Object.keys(m);
  for (const key of byKind) { const hit = pick(key); if (hit && typeof hit[1] === 'number') return hit; }
  const id = run.identification || {};
  if (id.kd_nm_per_rad !== undefined) return ['kd_nm_per_rad', id.kd_nm_per_rad];
  if (id.kc_m3 !== undefined) return ['kc_m3', id.kc_m3];
  return null;
}

/** A headline as the row shows it, with its label and unit ("Overshoot 12.3 %"). */
export function headlineText(h) {
  if (!h) return '–';
  const table = h[0] in IDENTIFICATION ? IDENTIFICATION : METRICS;
  // "Kd = J·ωn² (…)" reads as Kd in a cell.
  const [label, unit] = table[h[0]] ? [table[h[0]][0].split(' = ')[0], table[h[0]][1]] : [h[0], unitFromName(h[0])];
  return `${label} ${fmtMetric(h[0], h[1], table)}${unit ? ` ${unit}` : ''}`;
}

/**
 * Orders two runs by their headline metric without mixing units: runs of one metric (overshoot in
 * %, RMS error in degrees, …) stay together, the metrics in the report's order, and within one the
 * values sort (`ascending` or not); runs with no headline last.
 */
export function compareHeadlines(a, b, ascending = true) {
  const [x, y] = [headline(a), headline(b)];
  if (!x || !y) return (x ? -1 : 0) + (y ? 1 : 0);
  const order = [...Object.keys(METRICS), ...Object.keys(IDENTIFICATION)];
  const rank = (key) => (order.includes(key) ? order.indexOf(key) : order.length);
  if (x[0] !== y[0]) return rank(x[0]) - rank(y[0]) || (x[0] < y[0] ? -1 : 1);
  if (x[1] === y[1]) return 0;
  return (x[1] < y[1] ? -1 : 1) * (ascending ? 1 : -1);
}
