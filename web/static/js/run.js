// One archived run: its description, gains, metrics, notes, events, and plots of the whole run
// that the server downsamples; zooming in fetches the span again at full resolution.

import { $, api, el, fmt, fmtGain, toast, setBadge, fillMetrics, IDENTIFICATION, presets, gainLabel, tableGains, splitList, waitForRun, settleBadge } from './common.js';
import { signalPlots, PREDICTED, predictedAt, addScopeTools } from './plots.js';

const runId = Number($('#run').dataset.runId);
const MAX_POINTS = 2000;
let plots = [];
/** The launch's pre-flight trace, drawn dashed over the measured angle. */
let predicted = null;
/** Marks on every plot: {t_s, label} of each gain change and the run's trip. */
let markers = [];
let busy = false;

/** A gain's [label, unit]; `error_against` says what it is. */
const GAIN_LABEL = (key) => (key === 'error_against' ? ['Error against', ''] : gainLabel(key));
/** The entries of a gains object worth listing: every gain the run was given, not its law's tag. */
const givenGains = (gains) => Object.entries(gains || {}).filter(([k, v]) => k !== 'kind' && v !== null && v !== undefined);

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
    ['Software', run.git_commit ? `${run.software_version} (commit ${run.git_commit.slice(0, 12)})` : run.software_version],
    ['Launched by', run.launched_by || '–'],
  ];
  if (run.batch_id) rows.push(['Batch', el('a', { href: `/batches?id=${run.batch_id}` }, `batch ${run.batch_id}`)]);
  if (run.core_version && run.mode === 'realtime') rows.push(['Core', run.core_version]);
  if (run.rig_file_sha256) rows.push(['Rig file', `SHA-256 ${run.rig_file_sha256}`]);
  if (spec.plant) rows.push(['Plant', JSON.stringify(spec.plant)]);
  $('#run-description').replaceChildren(...rows.flatMap(([k, v]) => [el('dt', {}, k), el('dd', {}, v)]));
  $('#run-spec').textContent = JSON.stringify(spec, null, 2);
}

async function describeGains(run) {
  const controller = (run.spec || {}).controller;
  const box = $('#run-gains');
  if (!controller) { box.replaceChildren(el('dt', {}, 'Controller'), el('dd', {}, 'none (open loop)')); return; }
  const preset = (await presets())[run.muscle];
  const defaults = tableGains(preset, controller.kind);
  if (controller.kind === 'pi_ff') defaults.error_against = 'filtered';
  const source = controller.kind === 'pi' ? 'Table 4.1' : 'Table 4.2';
  const rows = [el('dt', {}, 'Law'), el('dd', {}, controller.kind === 'pi' ? 'PI' : 'PI + feed-forward')];
  for (const [key, fallback] of Object.entries(defaults)) {
    const [label, unit] = GAIN_LABEL(key);
    const given = controller[key] !== undefined && controller[key] !== null;
    const value = given ? controller[key] : fallback;
    rows.push(el('dt', {}, label), el('dd', { 'data-gain': key }, `${typeof value === 'number' ? fmtGain(value) : value}${unit ? ` ${unit}` : ''}${given ? '' : ` (${source})`}`));
  }
  box.replaceChildren(...rows);
}

/** Live gain changes during the run: when (run time) and the gains after each. */
function showGainHistory(history) {
  const changes = history || [];
  $('#gain-changes').textContent = changes.length === 0 ? 'Launch gains, never changed.'
    : `Launch gains above, changed ${changes.length} time${changes.length === 1 ? '' : 's'} during the run:`;
  $('#gain-history').replaceChildren(...changes.map((change) => {
    const gains = givenGains(change.gains)
      .map(([k, v]) => { const [label, unit] = GAIN_LABEL(k); return `${label} ${typeof v === 'number' ? fmtGain(v) : v}${unit ? ` ${unit}` : ''}`; }).join(', ');
    return el('li', { 'data-t': change.t_s }, `t = ${fmt(change.t_s, 3)} s: ${gains}`);
  }));
}

/** An event in words. */
function eventText(kind, b) {
  switch (kind) {
    case 'preflight': {
      const acknowledged = (b.acknowledged || []).length ? `, acknowledged: ${b.acknowledged.join(', ')}` : '';
      return `pre-flight check for the ${b.for === 'gains' ? 'gain change' : 'launch'}: ${b.verdict}${(b.reasons || []).length ? ` (${b.reasons.join(', ')})` : ''}${acknowledged}`;
    }
    case 'experiment_started': return `started: ${b.total_ticks} ticks planned`;
    case 'experiment_ended': return `ended: ${b.reason}, ${b.samples} samples${b.overruns ? `, ${b.overruns} late ticks (worst ${fmt(b.worst_lateness_us, 0)} µs)` : ''}`;
    case 'gains_applied': {
      const gains = givenGains(b.gains).map(([k, v]) => `${GAIN_LABEL(k)[0]} ${v}`).join(', ');
      return `gains changed to ${gains} at t = ${fmt(b.t_s, 3)} s`;
    }
    case 'gains_changed': return 'the core applied the new gains (bumpless)';
    case 'overrun_burst': return `${b.count} late tick${b.count === 1 ? '' : 's'} (worst ${fmt(b.worst_lateness_us, 0)} µs)`;
    case 'tripped': return `TRIPPED: ${(b.trip || {}).reason || 'trip'}`;
    case 'archive_failed': return `archive failed (${b.error}): ${b.spilled_samples} samples spilled to ${b.spill_file}`;
    default: {
      const { run, trace, ...rest } = b;
      return Object.keys(rest).length ? `${kind} ${JSON.stringify(rest)}` : kind;
    }
  }
}

/** The run's events in words, timed from its start (wall-clock time on hover). */
function showEvents(events, startedAt) {
  const start = startedAt ? Date.parse(startedAt) : null;
  $('#run-events').replaceChildren(...(events || []).map((e) => {
    const { kind, ...body } = e.body || {};
    const at = Date.parse(e.at);
    const when = start !== null && Number.isFinite(at) ? `t = ${fmt((at - start) / 1000, 2)} s` : new Date(e.at).toLocaleTimeString();
    return el('li', { 'data-kind': e.kind }, el('time', { datetime: e.at, title: new Date(e.at).toLocaleString() }, when), ` ${eventText(e.kind, body)}`);
  }));
  if (!(events || []).length) $('#run-events').replaceChildren(el('li', { class: 'hint' }, 'no events'));
}

function makePlots() {
  plots = signalPlots(['angle', 'error', 'pressure', 'control'],
    { syncKey: `run-${runId}`, onZoom: (min, max) => loadSamples(min, max), markers: () => markers });
  for (const [i, name] of ['angle', 'error', 'pressure', 'control'].entries()) {
    addScopeTools(document.getElementById(`plot-${name}`), plots[i].plot, name, `run-${runId}`);
  }
}

async function loadSamples(from, to) {
  if (busy) return;
  busy = true;
  try {
    const params = new URLSearchParams({ max_points: MAX_POINTS });
    if (from !== undefined) { params.set('from_s', from); params.set('to_s', to); }
    const body = await api(`/runs/${runId}/samples?${params}`);
    body[PREDICTED] = predictedAt(predicted, body.t_s);
    $('#run').dataset.predicted = String(body[PREDICTED].filter((v) => v !== null).length);
    for (const { plot, columns } of plots) plot.setData([body.t_s, ...columns.map((c) => body[c])]);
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
  const tags = splitList($('#run-tags').value);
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
  for (const { plot } of plots) plot.over.addEventListener('dblclick', () => loadSamples());
  const run = await api(`/runs/${runId}`);
  setBadge('run-status', run.status, run.status, run.metrics);
  const settle = settleBadge(run.metrics);
  $('#run-settling').replaceChildren(...(settle ? [settle] : []));
  describe(run);
  await describeGains(run);
  // A run cut short by a fault has none, and says why rather than "none for this kind of run".
  const cut = ['aborted', 'interrupted'].includes(run.status) ? `not computed: the run was ${run.status}` : undefined;
  fillMetrics($('#run-metrics tbody'), run.metrics, undefined, cut);
  fillMetrics($('#run-identification tbody'), run.identification, IDENTIFICATION, cut);
  $('#run-tags').value = (run.tags || []).join(', ');
  $('#run-notes').value = run.notes || '';
  showEvents(run.events, run.started_at);
  const check = (run.events || []).find((e) => e.kind === 'preflight' && e.body && e.body.for === 'launch');
  predicted = check ? check.body.trace : null;
  showGainHistory(run.gain_history);
  markers = (run.gain_history || []).map((change, i) => ({ t_s: change.t_s, label: `gains ${i + 1}` }));
  const ended = (run.events || []).find((e) => e.kind === 'experiment_ended' && e.body && e.body.trip);
  if (ended) markers.push({ t_s: ended.body.trip.t_s, label: `trip: ${ended.body.trip.reason}` });
  $('#run').dataset.markers = String(markers.length);
  await loadSamples();
  // A run still in progress (up to an hour on a rig): show it whole once it ends.
  if (['queued', 'running'].includes(run.status)) {
    await waitForRun(runId, { everyMs: 1000, timeoutMs: Infinity });
    location.reload();
  }
}

start().catch((e) => toast(e.message, { error: true }));
