// The console's stability check: the server's `POST /analysis` verdict on the form as it is now
// (shortly after each edit), its margins and poles, and the terms a confirmed request carries.

import { $, api, el, fmt, readNumber } from './common.js';
import { labelOf } from './labels.js';
import { openLoop, readExperiment } from './console-experiment.js';
import { rig } from './console-rig.js';

/** The last check: `{key: the request as JSON, result}`, or null. */
let analysis = null;
let timer = null;

/** The last check's result, or null. */
export function lastAnalysis() {
  return analysis ? analysis.result : null;
}

/** The verdict on screen no longer answers the form: say so at once, and check again shortly. */
export function scheduleAnalysis() {
  const verdict = $('#stability-verdict');
  verdict.dataset.verdict = 'pending';
  verdict.dataset.key = '';
  verdict.className = 'verdict';
  verdict.textContent = 'Checking these gains…';
  clearTimeout(timer);
  timer = setTimeout(analyze, 200);
}

/** Checks now (a check already scheduled is dropped). */
export function analyzeNow() {
  clearTimeout(timer);
  return analyze();
}

function analysisBody() {
  const experiment = readExperiment();
  if (!experiment || !rig.preset || !experiment.controller) return null;
  const [lagMs, lagError] = readNumber($('#valve-lag'));
  if (lagError) return null;
  const body = { muscle: rig.preset.id, ...experiment, plant: {} };
  if (lagMs !== null) body.plant.pressure_lag_s = lagMs / 1000;
  if (rig.identified && $('#use-identified').checked) {
    for (const key of ['kd_nm_per_rad', 'c_nm_s_per_rad', 'kc_m3']) {
      if (rig.identified[key]) body.plant[key] = rig.identified[key];
    }
  }
  if (rig.description) body.rate_hz = rig.description.rate_hz;
  return body;
}

async function analyze() {
  const verdict = $('#stability-verdict');
  const key = analysisKey();
  const answer = (kind, text, className) => {
    Object.assign(verdict.dataset, { verdict: kind, key });
    verdict.textContent = text;
    verdict.className = className;
  };
  if (openLoop()) {
    analysis = null;
    answer('open_loop', 'Open loop: no controller to check.', 'verdict');
    return;
  }
  const body = analysisBody();
  if (!body) {
    analysis = null;
    answer('invalid', 'Fix the marked fields to check stability.', 'verdict warn');
    return;
  }
  try {
    const result = await api('/analysis', { method: 'POST', body });
    if (key !== analysisKey()) return; // a newer edit is on its way
    analysis = { key, result };
    showAnalysis(result);
    verdict.dataset.key = key;
  } catch (e) {
    if (key !== analysisKey()) return;
    analysis = null;
    answer('error', `Cannot analyse: ${e.message}`, 'verdict bad');
  }
}

/**
 * The form the stability check answers, as text: the verdict carries it (`data-key`), so a reader
 * (or a test) can tell a verdict on the gains now shown from one on the gains before.
 */
export function analysisKey() {
  return openLoop() ? 'open loop' : JSON.stringify(analysisBody());
}

/** The verdict on the form as it is now ('ok', 'caution', 'unsafe' or 'unknown'). */
export async function verdictNow() {
  if (!analysis || analysis.key !== analysisKey()) await analyze();
  return analysis ? analysis.result.verdict : 'unknown';
}

/** The verdict in words, for a confirmation. */
export function verdictText(kind) {
  return kind === 'unknown'
    ? 'The stability check could not run for these gains.'
    : `${$('#stability-verdict').textContent} Gain margin ${$('#an-gm').textContent}, phase margin ${$('#an-pm').textContent}.`;
}

function predictionText(p) {
  if (!p) return '';
  if (p.class === 'sustained_oscillation') return ` The dry run oscillates ${fmt(p.amplitude_deg, 2)}° at ${fmt(p.frequency_hz, 1)} Hz.`;
  if (p.class === 'trips') return ` The dry run trips (${p.limit}) at ${fmt(p.t_s, 2)} s.`;
  if (p.class === 'diverges') return ' The dry run diverges.';
  if (p.class === 'slow') return ' The dry run does not settle within the duration.';
  return '';
}

function showAnalysis(a) {
  const verdict = $('#stability-verdict');
  const kind = a.verdict;
  // Each `Reason` in words (labels.js); a reason new to this page shows by its name.
  const why = (a.reasons || []).map((r) => labelOf(r)).join('; ');
  verdict.textContent = {
    unsafe: `Unsafe: ${why}.${predictionText(a.prediction)}`,
    caution: `Caution: ${why}.${predictionText(a.prediction)}`,
    ok: 'OK: the margins are fine and the dry run settles onto the reference.',
  }[kind];
  verdict.className = `verdict ${{ unsafe: 'bad', caution: 'warn', ok: 'ok' }[kind]}`;
  verdict.dataset.verdict = kind;
  $('#an-gm').textContent = a.gain_margin_db === null ? '∞' : `${fmt(a.gain_margin_db, 1)} dB`;
  $('#an-pm').textContent = a.phase_margin_deg === null ? '∞' : `${fmt(a.phase_margin_deg, 1)}°`;
  $('#an-dm').textContent = !a.stable ? 'none' : a.delay_margin_s === null ? '∞' : `${fmt(a.delay_margin_s * 1000, 1)} ms`;
  $('#an-xo').textContent = a.crossover_hz === null ? '–' : `${fmt(a.crossover_hz, 2)} Hz`;
  $('#an-poles').replaceChildren(...a.poles.map((p) => el('li', { class: p.re >= 0 ? 'bad' : '' },
    `${fmt(p.re, 2)} ${p.im < 0 ? '−' : '+'} ${fmt(Math.abs(p.im), 2)}j`)));
}

/** What a confirmed request tells the server's check: the reasons accepted and the valve lag assumed. */
export function checkTerms() {
  const [lagMs] = readNumber($('#valve-lag'));
  const terms = { acknowledge: analysis ? analysis.result.reasons : [] };
  if (lagMs !== null) terms.model = { pressure_lag_s: lagMs / 1000 };
  return terms;
}
