// Comparison of up to 12 runs: the chosen signals (θ, error, pressures) overlaid on a common time
// base (aligned at each experiment's start), one plot per signal stacked with a shared cursor, as
// SDI and PlotJuggler do; each run's difference from the first, per signal; and a metrics table with
// deltas.

import { $, $$, api, el, toast, metricLabel, fmtMetric, splitList, settleBadge, runLegend } from './common.js';
import { timePlot, PALETTE } from './plots.js';

/** The plots drawn, destroyed before the next drawing. */
let plots = [];

function ids() {
  return splitList($('#compare-runs').value);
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

/** The signals ticked, in the form's order (θ when none is). */
function chosenSignals() {
  const ticked = $$('#compare-signals input:checked').map((i) => ({ name: i.value, label: i.dataset.label }));
  return ticked.length ? ticked : [{ name: 'theta_deg', label: 'Angle θ (°)' }];
}

/** A plot of its own in `box`, for one signal. */
function addPlot(box, signal, opts, data) {
  const container = el('div', { class: 'plot', 'data-signal': signal, role: 'img', 'aria-label': `${opts.yLabel} of every run against time` });
  box.append(container);
  const plot = timePlot(container, { syncKey: 'compare', ...opts });
  plot.setData(data);
  plots.push(plot);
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
  keepInAddress();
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

/** The runs and the signals in the address (θ alone, the default, unsaid), so a comparison can be
 * bookmarked and shared. */
function keepInAddress() {
  const signals = chosenSignals().map((s) => s.name).join(',');
  const extra = signals === 'theta_deg' ? '' : `&signals=${signals}`;
  history.replaceState(null, '', `/compare?runs=${ids().join(',')}${extra}`);
}

/** Draws each chosen signal of every compared run, and its difference from the first. */
function plot(body, runs) {
  plots.forEach((p) => p.destroy());
  plots = [];
  const overlayBox = $('#plot-overlay');
  const differenceBox = $('#plot-difference');
  overlayBox.replaceChildren();
  differenceBox.replaceChildren();
  const compared = body.runs.map((r) => runs.get(r.run)); // the API leaves out runs without samples
  const series = compared.map((run, i) => ({ label: runLegend(run), stroke: PALETTE[i % PALETTE.length], width: i === 0 ? 2 : 1.5 }));
  const first = body.runs.length ? body.runs[0].run : '–';
  const signals = chosenSignals();
  for (const { name, label } of signals) {
    const overlaySeries = [...series];
    const overlayData = [body.t_s, ...body.runs.map((r) => r.series[name])];
    if (name === 'theta_deg' && body.runs.length) {
      overlaySeries.push({ label: `θ ref of run ${first}`, stroke: '#57606a', dash: [6, 4], width: 1 });
      overlayData.push(body.runs[0].series.theta_ref_deg);
    }
    addPlot(overlayBox, name, { yLabel: label, height: signals.length > 1 ? 200 : 280, series: overlaySeries }, overlayData);
    addPlot(differenceBox, name, {
      yLabel: `Δ ${label}`, height: signals.length > 1 ? 150 : 200,
      series: series.slice(1).map((s) => ({ ...s, label: `${s.label} − run ${first}` })),
    }, [body.t_s, ...body.differences.map((d) => d[name])]);
  }
  $('#first-run').textContent = first;
  overlayBox.dataset.runs = String(body.runs.length);
  overlayBox.dataset.signals = signals.map((s) => s.name).join(',');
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

/** Ticks the signals the address names (`?signals=theta_deg,error_deg`), else leaves θ ticked. */
function signalsFromAddress() {
  const named = splitList(new URLSearchParams(location.search).get('signals') || '');
  if (!named.length) return;
  $$('#compare-signals input').forEach((i) => { i.checked = named.includes(i.value); });
}

signalsFromAddress();
$('#compare-form').addEventListener('submit', (e) => { e.preventDefault(); compare(); });
$$('#compare-signals input').forEach((i) => i.addEventListener('change', () => {
  if (!fetched) return;
  keepInAddress();
  plot(fetched.body, fetched.runs);
}));
if (ids().length) compare().catch((e) => toast(e.message, { error: true }));
else $('#compare-error').textContent = 'Give run ids above, or select runs on the Runs page.';
