// One archived run: its description, gains, metrics, notes, events, and plots of the whole run
// that the server downsamples; zooming in fetches the span again at full resolution.

import { $, api, el, fmt, toast, badge, fillMetrics, IDENTIFICATION, presets } from './common.js';
import { timePlot } from './plots.js';

const runId = Number($('#run').dataset.runId);
const MAX_POINTS = 2000;
let plots = [];
let busy = false;

const GAIN_LABELS = {
  kp: ['Kp', 'psi/rad'], ki: ['Ki', 'psi/(rad·s)'], kfp: ['Kfp', 'psi/rad'], kfv: ['Kfv', 'psi·s/rad'],
  lpf_tau_s: ['Filter τ', 's'], error_against: ['Error against', ''],
};

function describe(run) {
  const spec = run.spec || {};
  const ref = spec.reference || {};
  const refText = Object.entries(ref).filter(([k]) => k !== 'kind').map(([k, v]) => `${k} = ${Array.isArray(v) ? v.join(', ') : v}`).join(', ');
  const rows = [
    ['Mode', run.rig ? `${run.mode} on rig ${run.rig}` : run.mode],
    ['Muscle', run.muscle],
    ['Reference', `${run.reference_kind}${refText ? ` (${refText})` : ''}`],
    ['Duration', `${spec.duration_s} s at ${run.rate_hz} Hz`],
    ['Samples', run.sample_count],
    ['Created', new Date(run.created_at).toLocaleString()],
    ['Ended', run.ended_at ? `${new Date(run.ended_at).toLocaleString()} (${run.end_reason || run.status})` : '–'],
    ['Software', run.software_version],
  ];
  if (run.batch_id) rows.push(['Batch', el('a', { href: `/batches?id=${run.batch_id}` }, `batch ${run.batch_id}`)]);
  if (spec.plant) rows.push(['Plant', JSON.stringify(spec.plant)]);
  $('#run-description').replaceChildren(...rows.flatMap(([k, v]) => [el('dt', {}, k), el('dd', {}, v)]));
  $('#run-spec').textContent = JSON.stringify(spec, null, 2);
}

async function describeGains(run) {
  const controller = (run.spec || {}).controller;
  const box = $('#run-gains');
  if (!controller) { box.replaceChildren(el('dt', {}, 'Controller'), el('dd', {}, 'none (open loop)')); return; }
  const preset = (await presets())[run.muscle];
  const table = controller.kind === 'pi' ? preset.pi : preset.feed_forward;
  const defaults = controller.kind === 'pi'
    ? { kp: table.kp_psi_per_rad, ki: table.ki_psi_per_rad_s }
    : { kp: table.kp_psi_per_rad, ki: table.ki_psi_per_rad_s, kfp: table.kfp_psi_per_rad, kfv: table.kfv_psi_s_per_rad, lpf_tau_s: table.lpf_tau_s, error_against: 'filtered' };
  const source = controller.kind === 'pi' ? 'Table 4.1' : 'Table 4.2';
  const rows = [el('dt', {}, 'Law'), el('dd', {}, controller.kind === 'pi' ? 'PI' : 'PI + feed-forward')];
  for (const [key, fallback] of Object.entries(defaults)) {
    const [label, unit] = GAIN_LABELS[key];
    const given = controller[key] !== undefined && controller[key] !== null;
    const value = given ? controller[key] : fallback;
    rows.push(el('dt', {}, label), el('dd', { 'data-gain': key }, `${value}${unit ? ` ${unit}` : ''}${given ? '' : ` (${source})`}`));
  }
  box.replaceChildren(...rows);
}

function showEvents(events) {
  $('#run-events').replaceChildren(...(events || []).map((e) => {
    const { kind, ...rest } = e.body || {};
    delete rest.run;
    const detail = Object.keys(rest).length ? ` ${JSON.stringify(rest)}` : '';
    return el('li', {}, el('time', { datetime: e.at }, new Date(e.at).toLocaleTimeString()), ` ${e.kind}${detail}`);
  }));
  if (!(events || []).length) $('#run-events').replaceChildren(el('li', { class: 'hint' }, 'no events'));
}

function makePlots() {
  const common = { syncKey: `run-${runId}`, onZoom: (min, max) => loadSamples(min, max) };
  plots = [
    [timePlot($('#plot-angle'), { ...common, yLabel: 'angle (°)', height: 220, series: [{ label: 'θ', stroke: '#0b5cad', width: 2 }, { label: 'θ ref', stroke: '#d1495b', dash: [6, 4] }] }), ['theta_deg', 'theta_ref_deg']],
    [timePlot($('#plot-error'), { ...common, yLabel: 'error (°)', height: 140, series: [{ label: 'θ error', stroke: '#6a4c93' }] }), ['error_deg']],
    [timePlot($('#plot-pressure'), { ...common, yLabel: 'pressure (psi)', height: 180, series: [{ label: 'P1 cmd', stroke: '#2a9d8f', dash: [5, 3] }, { label: 'P1', stroke: '#2a9d8f', width: 2 }, { label: 'P2 cmd', stroke: '#e9a03b', dash: [5, 3] }, { label: 'P2', stroke: '#e9a03b', width: 2 }] }), ['p1_cmd_psi', 'p1_psi', 'p2_cmd_psi', 'p2_psi']],
    [timePlot($('#plot-control'), { ...common, yLabel: 'control (psi)', height: 160, series: [{ label: 'P term', stroke: '#1982c4' }, { label: 'I term', stroke: '#8c564b' }, { label: 'feed-forward', stroke: '#90be6d' }] }), ['u_p_psi', 'u_i_psi', 'u_ff_psi']],
  ];
}

async function loadSamples(from, to) {
  if (busy) return;
  busy = true;
  try {
    const params = new URLSearchParams({ max_points: MAX_POINTS });
    if (from !== undefined) { params.set('from_s', from); params.set('to_s', to); }
    const body = await api(`/runs/${runId}/samples?${params}`);
    for (const [plot, columns] of plots) plot.setData([body.t_s, ...columns.map((c) => body[c])]);
    const full = body.returned === body.total_samples;
    $('#zoom-info').textContent = from === undefined
      ? `${body.returned} of ${body.total_samples} samples${full ? '' : ' (downsampled, extremes kept)'}`
      : `${fmt(from, 3)}–${fmt(to, 3)} s: ${body.returned} of ${body.total_samples} samples${full ? ' (full resolution)' : ''}`;
    $('#run').dataset.points = String(body.returned);
    $('#run').dataset.zoomed = from === undefined ? 'false' : 'true';
  } catch (e) {
    toast(`Samples: ${e.message}`, { error: true });
  } finally {
    busy = false;
  }
}

async function saveNotes(event) {
  event.preventDefault();
  const tags = $('#run-tags').value.split(',').map((t) => t.trim()).filter(Boolean);
  try {
    await api(`/runs/${runId}`, { method: 'PATCH', body: { notes: $('#run-notes').value, tags } });
    $('#notes-saved').textContent = 'Saved.';
  } catch (e) {
    $('#notes-saved').textContent = e.message;
  }
}

async function start() {
  makePlots();
  $('#notes-form').addEventListener('submit', saveNotes);
  $('#reset-zoom').addEventListener('click', () => loadSamples());
  for (const [plot] of plots) plot.over.addEventListener('dblclick', () => loadSamples());
  let run = await api(`/runs/${runId}`);
  $('#run-status').replaceWith(Object.assign(badge(run.status), { id: 'run-status' }));
  describe(run);
  await describeGains(run);
  fillMetrics($('#run-metrics tbody'), run.metrics);
  fillMetrics($('#run-identification tbody'), run.identification, IDENTIFICATION);
  $('#run-tags').value = (run.tags || []).join(', ');
  $('#run-notes').value = run.notes || '';
  showEvents(run.events);
  await loadSamples();
  // A run still in progress: refresh until it ends.
  while (['queued', 'running'].includes(run.status)) {
    await new Promise((r) => setTimeout(r, 1000));
    run = await api(`/runs/${runId}`);
    if (!['queued', 'running'].includes(run.status)) location.reload();
  }
}

start().catch((e) => toast(e.message, { error: true }));
