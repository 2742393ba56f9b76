// Gain sweeps: a grid over any two gains, simulated as a batch or run in real time from a rig's
// queue (after the one confirmation gate, gate.js, for points that are unsafe or could not be
// checked); its progress, every run's metrics, and a heat map of one metric over the grid whose
// cells link to their runs.

import { $, api, el, toast, readNumber, setInvalid, metricLabel, fmtMetric, METRICS, sleep, gainLabel, setBadge, settling, ready } from './common.js';
import { enumValues, lawGains, referenceKinds } from './contract.js';
import { inReadingOrder, labelOf } from './labels.js';
import { kindInfo } from './reference-form.js';
import { passGate } from './gate.js';
import { colourOf, colourSpan } from './heatmap-scale.js';

/** The reference fields this form has inputs for: a kind needing no other field can be swept. */
const FORM_FIELDS = { amplitude_deg: '#b-amplitude', period_s: '#b-period' };

/**
 * The sweep form's choices from the API's contract: each law's sweepable gains ([grid path,
 * label with unit]) and the reference kinds whose required fields this form has.
 */
const choices = { gains: {}, references: [] };

function fillChoices(doc) {
  choices.gains = Object.fromEntries(Object.entries(lawGains(doc)).map(([law, names]) =>
    [law, inReadingOrder(names).map((n) => { const [label, unit] = gainLabel(n); return [`controller.${n}`, unit ? `${label} (${unit})` : label]; })]));
  choices.references = referenceKinds(doc)
    .filter((k) => !kindInfo(k.kind).openLoop && k.fields.every((f) => !f.required || f.name in FORM_FIELDS));
  const fill = (select, values, label = (v) => v) => select.replaceChildren(...values.map((v) => el('option', { value: v }, label(v))));
  fill($('#b-muscle'), enumValues(doc, 'MuscleId'));
  fill($('#b-controller'), Object.keys(choices.gains), labelOf);
  fill($('#b-reference'), choices.references.map((k) => k.kind));
}
let polling = 0;
let latest = null;

function fillGainSelects() {
  const gains = choices.gains[$('#b-controller').value] || [];
  if (!gains.length) return;
  for (const [select, fallback] of [[$('#b-x-gain'), 0], [$('#b-y-gain'), 1]]) {
    const previous = select.value;
    select.replaceChildren(...gains.map(([path, label]) => el('option', { value: path }, label)));
    select.value = gains.some(([p]) => p === previous) ? previous : gains[fallback][0];
  }
  updateSize();
}

function axis(prefix) {
  const inputs = ['from', 'to', 'n'].map((k) => $(`#b-${prefix}-${k}`));
  const [from, to, n] = inputs.map(checked);
  if (from === null || to === null || n === null) return null;
  const steps = Math.round(n);
  if (steps === 1) return [from];
  return Array.from({ length: steps }, (_, i) => Number((from + ((to - from) * i) / (steps - 1)).toPrecision(6)));
}

function updateSize() {
  const x = axis('x');
  const y = axis('y');
  $('#batch-size').textContent = x && y ? `${x.length} × ${y.length} = ${x.length * y.length} runs` : '';
}

/** A number input's value, or null with the input marked invalid. */
function checked(input) {
  const [value, error] = readNumber(input);
  setInvalid(input, error);
  return error ? null : value;
}

function request() {
  const x = axis('x');
  const y = axis('y');
  const [amplitude, period, duration] = ['#b-amplitude', '#b-period', '#b-duration'].map((id) => checked($(id)));
  const xPath = $('#b-x-gain').value;
  const yPath = $('#b-y-gain').value;
  if (!x || !y || [amplitude, period, duration].includes(null)) return [null, 'Fix the marked fields first.'];
  if (xPath === yPath) return [null, 'Sweep two different gains.'];
  const kind = $('#b-reference').value;
  // The form's fields this kind has (amplitude, and the period of a periodic one).
  const variant = choices.references.find((k) => k.kind === kind);
  const values = { amplitude_deg: amplitude, period_s: period };
  const reference = { kind };
  for (const f of variant ? variant.fields : []) if (f.name in values) reference[f.name] = values[f.name];
  return [{
    base: { muscle: $('#b-muscle').value, controller: { kind: $('#b-controller').value }, reference, duration_s: duration },
    grid: { [xPath]: x, [yPath]: y },
  }, null];
}

/** The grid's experiments: the base with each combination of the grid's values set at its path. */
function gridPoints(base, grid) {
  let points = [{ experiment: base, label: [] }];
  for (const [path, values] of Object.entries(grid)) {
    points = points.flatMap(({ experiment, label }) => values.map((v) => {
      const copy = structuredClone(experiment);
      const keys = path.split('.');
      let at = copy;
      for (const k of keys.slice(0, -1)) at = at[k] = at[k] || {};
      at[keys[keys.length - 1]] = v;
      return { experiment: copy, label: [...label, `${keys[keys.length - 1]} ${v}`] };
    }));
  }
  return points.map(({ experiment, label }) => ({ experiment, label: label.join(', ') }));
}

/** Each grid point's pre-flight check on rig `name` (its muscle, rate and identified parameters). */
async function checksOn(name, body) {
  const path = `/rigs/${encodeURIComponent(name)}`;
  const described = await api(path);
  const saved = await api(`${path}/parameters`).catch(() => ({}));
  const identified = { ...(saved.rig_file || {}), ...(saved.parameters || {}) };
  const plant = Object.fromEntries(['kd_nm_per_rad', 'c_nm_s_per_rad', 'kc_m3'].filter((k) => identified[k]).map((k) => [k, identified[k]]));
  const rate = described.rig ? { rate_hz: described.rig.rate_hz } : {};
  const points = gridPoints(body.base, body.grid);
  // A few at a time: each check is a dry run on the server's cores.
  const checks = [];
  for (let i = 0; i < points.length; i += 4) {
    checks.push(...await Promise.all(points.slice(i, i + 4).map(async ({ experiment, label }) => {
      const result = await api('/analysis', { method: 'POST', body: { muscle: described.muscle, ...experiment, plant, ...rate } }).catch(() => null);
      return { label, result };
    })));
  }
  return checks;
}

/** A realtime sweep's body, once the gate is passed: null when the person declined. */
async function realtimeBody(name, body) {
  const { muscle, ...base } = body.base;
  const asked = { ...body, base };
  const acknowledge = await passGate(`Queue this sweep on rig ${name}, to run unattended?`, 'Queue anyway', await checksOn(name, asked));
  if (acknowledge === null) return null;
  if (acknowledge.length) base.acknowledge = acknowledge;
  return { ...asked, mode: 'realtime', rig: name };
}

async function start(event) {
  event.preventDefault();
  let [body, problem] = request();
  $('#batch-error').textContent = problem || '';
  if (!body) return;
  try {
    const target = $('#b-target').value;
    if (target.startsWith('rig:')) {
      body = await realtimeBody(target.slice(4), body);
      if (!body) { $('#batch-error').textContent = 'Not queued: the sweep was declined.'; return; }
    }
    const { batch_id: id } = await api('/batches', { method: 'POST', body });
    const [rows, cols] = Object.keys(body.grid);
    history.replaceState(null, '', `/batches?id=${id}&rows=${rows}&cols=${cols}`);
    watch(id);
    recent();
  } catch (e) {
    $('#batch-error').textContent = e.message;
  }
}

async function watch(id) {
  const token = ++polling;
  $('#batch-result').hidden = false;
  $('#batch-id').textContent = id;
  for (;;) {
    let batch;
    try {
      batch = await api(`/batches/${id}`);
    } catch (e) {
      toast(`Batch ${id}: ${e.message}`, { error: true });
      return;
    }
    if (token !== polling) return;
    // Rebuild the tables only when something changed.
    if (JSON.stringify(batch) !== JSON.stringify(latest)) {
      latest = batch;
      render(batch);
    }
    // completed, or incomplete (its queue item was removed or failed): no more runs will come.
    if (batch.status !== 'running') { recent(); return; }
    await sleep(500);
  }
}

function metricKeys(batch) {
  return [...new Set(batch.runs.flatMap((r) => Object.keys(r.metrics || {})))];
}

/** A grid value as typed: 6 significant digits, no trailing zeros. */
const num = (v) => (typeof v === 'number' ? String(Number(v.toPrecision(6))) : '–');

function render(batch) {
  setBadge('batch-status', batch.status);
  $('#batch-progress').max = batch.total;
  $('#batch-progress').value = batch.done;
  $('#batch-done').textContent = `${batch.done} of ${batch.total} runs done`;
  // Rows and columns as the sweep was set up (the URL keeps them); the API's params are unordered.
  const rows = new URLSearchParams(location.search).get('rows');
  const paths = Object.keys((batch.runs[0] || {}).params || {}).sort((a, b) => (b === rows) - (a === rows));
  const select = $('#b-metric');
  const keys = metricKeys(batch);
  if (keys.length && select.options.length !== keys.length) {
    const previous = select.value;
    select.replaceChildren(...keys.map((k) => el('option', { value: k }, metricLabel(k))));
    const preferred = ['overshoot_pct', 'rms_error_deg', 'max_error_deg'].find((k) => keys.includes(k));
    select.value = keys.includes(previous) ? previous : preferred || keys[0];
  }
  if (paths.length === 2) heatmap(batch, paths, select.value);
  runsTable(batch, paths, keys);
}

function heatmap(batch, [xPath, yPath], metric) {
  const xs = [...new Set(batch.runs.map((r) => r.params[xPath]))].sort((a, b) => a - b);
  const ys = [...new Set(batch.runs.map((r) => r.params[yPath]))].sort((a, b) => a - b);
  const values = batch.runs.map((r) => (r.metrics || {})[metric]).filter((v) => typeof v === 'number');
  const lo = Math.min(...values);
  const hi = Math.max(...values);
  $('#heatmap-caption').textContent = `${metricLabel(metric)}: rows ${xPath.replace('controller.', '')}, columns ${yPath.replace('controller.', '')}` +
    (values.length ? ` (${fmtMetric(metric, lo)} to ${fmtMetric(metric, hi)})` : '');
  // The colour scale: what the darkest and brightest colours stand for (from zero to a round
  // number past the largest value), in the metric's unit, and the values the cells span.
  const span = colourSpan(values);
  const unit = (METRICS[metric] || [])[1] || '';
  const withUnit = (v) => `${fmtMetric(metric, v)}${unit ? ` ${unit}` : ''}`;
  $('#heatmap-scale').replaceChildren(...(span
    ? [el('span', { class: 'label' }, `Colour: ${metricLabel(metric)}`), el('span', { class: 'lo' }, withUnit(span[0])),
      el('span', { class: 'bar', role: 'img', 'aria-label': `colour scale from ${withUnit(span[0])} (dark) to ${withUnit(span[1])} (bright)` }),
      el('span', { class: 'hi' }, withUnit(span[1])), el('span', { class: 'unit' }, `cells ${withUnit(lo)} to ${withUnit(hi)}`)]
    : []));
  $('#heatmap thead').replaceChildren(el('tr', {}, el('th', { scope: 'col' }, `${xPath.replace('controller.', '')} \\ ${yPath.replace('controller.', '')}`),
    ...ys.map((y) => el('th', { scope: 'col' }, num(y)))));
  $('#heatmap tbody').replaceChildren(...xs.map((x) => el('tr', {}, el('th', { scope: 'row' }, num(x)), ...ys.map((y) => {
    const run = batch.runs.find((r) => r.params[xPath] === x && r.params[yPath] === y);
    if (!run) return el('td', {}, '');
    const value = (run.metrics || {})[metric];
    if (typeof value !== 'number') {
      return el('td', {}, el('a', { href: `/runs/${run.run_id}`, 'data-run': run.run_id, title: `run ${run.run_id}: ${run.status}` }, run.status === 'completed' ? '–' : run.status));
    }
    const [background, dark] = colourOf(value, span);
    // A run that did not settle is marked (amber dashes, or red for one still oscillating).
    const how = settling(run.metrics);
    const marked = how === 'oscillating' || how === 'unsettled' ? ` ${how}` : '';
    const note = marked ? (how === 'oscillating' ? ' — still oscillating' : ' — did not settle') : '';
    return el('td', {}, el('a', { href: `/runs/${run.run_id}`, class: `${dark ? 'dark' : ''}${marked}`, style: `background:${background}`, 'data-run': run.run_id,
      'data-value': value, 'data-settling': how || '', title: `run ${run.run_id}: ${xPath} = ${x}, ${yPath} = ${y}, ${metricLabel(metric)} = ${fmtMetric(metric, value)}${note}` }, fmtMetric(metric, value)));
  }))));
}

function runsTable(batch, paths, keys) {
  $('#batch-table thead').replaceChildren(el('tr', {}, el('th', { scope: 'col' }, 'Run'), el('th', { scope: 'col' }, 'Status'),
    ...paths.map((p) => el('th', { scope: 'col' }, p.replace('controller.', ''))), ...keys.map((k) => el('th', { scope: 'col' }, metricLabel(k)))));
  $('#batch-table tbody').replaceChildren(...batch.runs.map((r) => el('tr', {},
    el('td', {}, el('a', { href: `/runs/${r.run_id}` }, r.run_id)), el('td', {}, r.status),
    ...paths.map((p) => el('td', { class: 'num' }, num(r.params[p]))),
    ...keys.map((k) => el('td', { class: 'num' }, fmtMetric(k, (r.metrics || {})[k]))))));
}

async function recent() {
  try {
    const { batches } = await api('/batches?limit=20');
    $('#recent-batches tbody').replaceChildren(...batches.map((b) => {
      const base = b.request.base || {};
      const grid = b.request.grid || {};
      const paths = Object.keys(grid);
      const rows = paths.map((p) => `${p.replace('controller.', '')} ×${grid[p].length}`).join(', ');
      const ref = base.reference ? base.reference.kind : `${(b.request.experiments || []).length} experiments`;
      const link = paths.length === 2 ? `/batches?id=${b.batch_id}&rows=${paths[0]}&cols=${paths[1]}` : `/batches?id=${b.batch_id}`;
      return el('tr', {}, el('td', {}, el('a', { href: link }, `batch ${b.batch_id}`)),
        el('td', {}, new Date(b.created_at).toLocaleString()),
        el('td', {}, [base.muscle, base.controller && base.controller.kind, ref].filter(Boolean).join(' ')),
        el('td', {}, rows || 'list'), el('td', {}, `${b.done} / ${b.total} ${b.status}`));
    }));
    if (!batches.length) $('#recent-batches tbody').replaceChildren(el('tr', {}, el('td', { colspan: 5, class: 'hint' }, 'no sweeps yet')));
  } catch (e) {
    toast(`Cannot list batches: ${e.message}`, { error: true });
  }
}

$('#b-controller').addEventListener('change', fillGainSelects);
$('#b-target').addEventListener('change', () => { $('#b-muscle').disabled = $('#b-target').value !== 'simulate'; });
$('#batch-form').addEventListener('input', updateSize);
$('#batch-form').addEventListener('submit', start);
$('#b-metric').addEventListener('change', () => latest && render(latest));
ready().then(fillChoices).catch((e) => toast(`Cannot read the API's contract: ${e.message}`, { error: true })).then(() => {
  fillGainSelects();
  const id = new URLSearchParams(location.search).get('id');
  if (id && /^\d+$/.test(id)) watch(Number(id));
  recent();
});
