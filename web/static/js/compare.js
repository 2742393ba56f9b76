// Comparison of up to 12 runs: the chosen signal overlaid on a common time base (aligned at each
// experiment's start), each run's difference from the first, and a metrics table with deltas.

import { $, api, el, toast, metricLabel, fmtMetric, splitList, settleBadge } from './common.js';
import { timePlot, PALETTE } from './plots.js';

let overlay = null;
let difference = null;

function ids() {
  return splitList($('#compare-runs').value);
}

/** "run 7: am-02 pi kp 60 sine": what tells the runs apart, gains the description set included. */
/** A short label for a run: its id, law and up to two of the gains it set (all of them on hover). */
function describe(run) {
  const controller = (run.spec || {}).controller || {};
  const gains = Object.entries(controller).filter(([k, v]) => k !== 'kind' && typeof v === 'number').map(([k, v]) => `${k} ${v}`);
  const short = gains.slice(0, 2).join(' ') + (gains.length > 2 ? ' …' : '');
  return `run ${run.id} · ${run.controller_kind || 'open loop'}${short ? ` ${short}` : ''}`;
}

/** Everything that tells a run apart, for its hover title. */
function fullDescription(run) {
  const controller = (run.spec || {}).controller || {};
  const gains = Object.entries(controller).filter(([k]) => k !== 'kind').map(([k, v]) => `${k} ${v}`).join(', ');
  return `run ${run.id}: ${run.muscle}, ${run.controller_kind || 'open loop'}${gains ? ` (${gains})` : ''}, ${run.reference_kind}`;
}

/** Metrics where smaller (in size) is better; the amplitude ratio is best at 1. */
const SMALLER_IS_BETTER = ['delay_s', 'rise_time_s', 'overshoot_pct', 'settling_time_s', 'steady_state_error_deg',
  'max_error_deg', 'rms_error_deg', 'phase_lag_s', 'model_error_rms_deg'];

/** 'better' or 'worse' than the first run's value, for the metrics where that is clear. */
function judge(key, value, base) {
  if (typeof value !== 'number' || typeof base !== 'number' || value === base) return null;
  const size = key === 'amplitude_ratio' ? (v) => Math.abs(1 - v) : SMALLER_IS_BETTER.includes(key) ? Math.abs : null;
  if (!size) return null;
  return size(value) < size(base) ? 'better' : 'worse';
}

function replot(container, existing, opts, data) {
  if (existing) existing.destroy();
  container.replaceChildren();
  const plot = timePlot(container, opts);
  plot.setData(data);
  return plot;
}

/** The last comparison fetched: the id list it was for, the API's answer and the runs by id. */
let fetched = null;

async function compare() {
  const list = ids();
  $('#compare-error').textContent = '';
  if (!list.length) {
    $('#compare-error').textContent = 'Give at least one run id (select runs on the Runs page).';
    return;
  }
  const key = list.join(',');
  history.replaceState(null, '', `/compare?runs=${key}`);
  if (!fetched || fetched.key !== key) {
    try {
      const [body, runs] = await Promise.all([
        api(`/compare?runs=${key}&max_points=3000`),
        Promise.all(list.map((id) => api(`/runs/${id}`))),
      ]);
      fetched = { key, body, runs: new Map(runs.map((r) => [r.id, r])) };
    } catch (e) {
      $('#compare-error').textContent = e.message;
      return;
    }
  }
  plot(fetched.body, fetched.runs);
}

/** Draws the chosen signal of every compared run, and its difference from the first. */
function plot(body, runs) {
  const signal = $('#compare-signal').value;
  const label = $('#compare-signal').selectedOptions[0].textContent;
  const compared = body.runs.map((r) => runs.get(r.run)); // the API leaves out runs without samples
  const series = compared.map((run, i) => ({ label: describe(run), stroke: PALETTE[i % PALETTE.length], width: i === 0 ? 2 : 1.5 }));
  const overlaySeries = [...series];
  const overlayData = [body.t_s, ...body.runs.map((r) => r.series[signal])];
  if (signal === 'theta_deg' && body.runs.length) {
    overlaySeries.push({ label: `θ ref of run ${body.runs[0].run}`, stroke: '#57606a', dash: [6, 4], width: 1 });
    overlayData.push(body.runs[0].series.theta_ref_deg);
  }
  overlay = replot($('#plot-overlay'), overlay, { yLabel: label, height: 280, syncKey: 'compare', series: overlaySeries }, overlayData);
  const first = body.runs.length ? body.runs[0].run : '–';
  $('#first-run').textContent = first;
  difference = replot($('#plot-difference'), difference, {
    yLabel: `Δ ${label}`, height: 200, syncKey: 'compare',
    series: series.slice(1).map((s) => ({ ...s, label: `${s.label} − run ${first}` })),
  }, [body.t_s, ...body.differences.map((d) => d[signal])]);
  $('#plot-overlay').dataset.runs = String(body.runs.length);
  metricsTable(body.metrics, body.metrics.map((m) => runs.get(m.run)));
}

function metricsTable(metrics, runs) {
  const keys = [...new Set(metrics.flatMap((m) => Object.keys(m.metrics || {})))];
  const head = el('tr', {}, el('th', { scope: 'col' }, 'Metric'),
    ...runs.map((r, i) => el('th', { scope: 'col' }, el('span', { class: 'swatch', style: `color:${PALETTE[i % PALETTE.length]}` }, '■ '),
      el('a', { href: `/runs/${r.id}`, title: fullDescription(r) }, `run ${r.id}`), ' ', settleBadge(r.metrics) || '', el('br'), el('small', {}, `${r.controller_kind || 'open loop'} ${r.reference_kind}`))));
  $('#compare-metrics thead').replaceChildren(head);
  $('#compare-metrics tbody').replaceChildren(...keys.map((key) => {
    return el('tr', { 'data-metric': key }, el('th', { scope: 'row' }, metricLabel(key)),
      ...metrics.map((m, i) => {
        const value = (m.metrics || {})[key];
        const delta = (m.delta || {})[key];
        const showDelta = i > 0 && delta !== undefined;
        const judged = showDelta ? judge(key, value, value - delta) : null;
        return el('td', { class: 'num' }, fmtMetric(key, value),
          showDelta ? el('small', { class: `delta ${judged || ''}` }, ` (Δ ${delta > 0 ? '+' : ''}${fmtMetric(key, delta)}${judged ? `, ${judged}` : ''})`) : null);
      }));
  }));
}

$('#compare-form').addEventListener('submit', (e) => { e.preventDefault(); compare(); });
$('#compare-signal').addEventListener('change', () => fetched && plot(fetched.body, fetched.runs));
if (ids().length) compare().catch((e) => toast(e.message, { error: true }));
else $('#compare-error').textContent = 'Give run ids above, or select runs on the Runs page.';
