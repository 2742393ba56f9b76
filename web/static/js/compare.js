// Comparison of up to 12 runs: the chosen signal overlaid on a common time base (aligned at each
// experiment's start), each run's difference from the first, and a metrics table with deltas.

import { $, api, el, fmt, toast, metricLabel, METRICS } from './common.js';
import { timePlot, PALETTE } from './plots.js';

let overlay = null;
let difference = null;

function ids() {
  return $('#compare-runs').value.split(',').map((s) => s.trim()).filter(Boolean);
}

/** "run 7: am-02 pi kp 60 sine": what tells the runs apart, gains the description set included. */
function describe(run) {
  const controller = (run.spec || {}).controller || {};
  const gains = Object.entries(controller).filter(([k]) => k !== 'kind').map(([k, v]) => `${k} ${v}`).join(' ');
  return `run ${run.id}: ${run.muscle} ${run.controller_kind || 'open loop'}${gains ? ` ${gains}` : ''} ${run.reference_kind}`;
}

function replot(container, existing, opts, data) {
  if (existing) existing.destroy();
  container.replaceChildren();
  const plot = timePlot(container, opts);
  plot.setData(data);
  return plot;
}

async function compare() {
  const list = ids();
  $('#compare-error').textContent = '';
  if (!list.length) {
    $('#compare-error').textContent = 'Give at least one run id (select runs on the Runs page).';
    return;
  }
  history.replaceState(null, '', `/compare?runs=${list.join(',')}`);
  const signal = $('#compare-signal').value;
  const label = $('#compare-signal').selectedOptions[0].textContent;
  let body;
  let runs;
  try {
    [body, runs] = await Promise.all([
      api(`/compare?runs=${list.join(',')}&max_points=3000`),
      Promise.all(list.map((id) => api(`/runs/${id}`))),
    ]);
  } catch (e) {
    $('#compare-error').textContent = e.message;
    return;
  }
  const series = body.runs.map((r, i) => ({ label: describe(runs[i]), stroke: PALETTE[i % PALETTE.length], width: i === 0 ? 2 : 1.5 }));
  const columns = body.runs.map((r) => r.series[signal]);
  const overlaySeries = [...series];
  const overlayData = [body.t_s, ...columns];
  if (signal === 'theta_deg') {
    overlaySeries.push({ label: `θ ref of run ${runs[0].id}`, stroke: '#57606a', dash: [6, 4], width: 1 });
    overlayData.push(body.runs[0].series.theta_ref_deg);
  }
  overlay = replot($('#plot-overlay'), overlay, { yLabel: label, height: 280, syncKey: 'compare', series: overlaySeries }, overlayData);
  $('#first-run').textContent = runs[0].id;
  const first = columns[0];
  const diffs = body.runs.slice(1).map((r, i) => {
    const fromServer = body.differences.find((d) => d.run === r.run);
    if (fromServer && fromServer[signal]) return fromServer[signal];
    return columns[i + 1].map((v, k) => (v === null || first[k] === null ? null : v - first[k]));
  });
  difference = replot($('#plot-difference'), difference, {
    yLabel: `Δ ${label}`, height: 200, syncKey: 'compare',
    series: series.slice(1).map((s) => ({ ...s, label: `${s.label} − run ${runs[0].id}` })),
  }, [body.t_s, ...diffs]);
  $('#plot-overlay').dataset.runs = String(body.runs.length);
  metricsTable(body.metrics, runs);
}

function metricsTable(metrics, runs) {
  const keys = [...new Set(metrics.flatMap((m) => Object.keys(m.metrics || {})))];
  const head = el('tr', {}, el('th', { scope: 'col' }, 'Metric'),
    ...runs.map((r, i) => el('th', { scope: 'col' }, el('span', { class: 'swatch', style: `color:${PALETTE[i % PALETTE.length]}` }, '■ '),
      el('a', { href: `/runs/${r.id}` }, `run ${r.id}`), el('br'), el('small', {}, `${r.controller_kind || 'open loop'} ${r.reference_kind}`))));
  $('#compare-metrics thead').replaceChildren(head);
  $('#compare-metrics tbody').replaceChildren(...keys.map((key) => {
    const digits = METRICS[key] ? METRICS[key][2] : 3;
    return el('tr', { 'data-metric': key }, el('th', { scope: 'row' }, metricLabel(key)),
      ...metrics.map((m, i) => {
        const value = (m.metrics || {})[key];
        const delta = (m.delta || {})[key];
        const showDelta = i > 0 && delta !== undefined;
        return el('td', { class: 'num' }, fmt(value, digits),
          showDelta ? el('small', { class: 'delta' }, ` (Δ ${delta > 0 ? '+' : ''}${fmt(delta, digits)})`) : null);
      }));
  }));
}

$('#compare-form').addEventListener('submit', (e) => { e.preventDefault(); compare(); });
$('#compare-signal').addEventListener('change', compare);
if (ids().length) compare().catch((e) => toast(e.message, { error: true }));
else $('#compare-error').textContent = 'Give run ids above, or select runs on the Runs page.';
