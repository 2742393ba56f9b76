// The console's stability check: the server's `POST /analysis` verdict on the form as it is now
// (shortly after each edit), its margins and poles, and the one gate every request that actuates
// (Start, Apply, Add to queue) passes: the verdict on exactly what it sends, a confirmation naming
// the reasons when that is not OK, and the reasons only the person's click acknowledges.

import { $, api, el, fmt, readNumber } from './common.js';
import { dampingText, passGate, predictionText } from './gate.js';
import { labelOf } from './labels.js';
import { openLoop, readExperiment } from './console-experiment.js';
import { rig, rigPath } from './console-rig.js';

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

/** The plant the check assumes: the rig's model as the form says (valve lag, identified values). */
function modelPlant() {
  const [lagMs, lagError] = readNumber($('#valve-lag'));
  if (lagError) return null;
  const plant = {};
  if (lagMs !== null) plant.pressure_lag_s = lagMs / 1000;
  if (rig.identified && $('#use-identified').checked) {
    for (const key of ['kd_nm_per_rad', 'c_nm_s_per_rad', 'kc_m3']) {
      if (rig.identified[key]) plant[key] = rig.identified[key];
    }
  }
  return plant;
}

function analysisBody() {
  const experiment = readExperiment();
  const plant = modelPlant();
  if (!experiment || !rig.preset || !experiment.controller || !plant) return null;
  const body = { muscle: rig.preset.id, ...experiment, plant };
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
async function verdictNow() {
  if (!analysis || analysis.key !== analysisKey()) await analyze();
  return analysis ? analysis.result.verdict : 'unknown';
}

/**
 * The gate before a request that actuates: the verdict on what it sends (`running`: new gains
 * `controller` for the running run, judged by the server's check of that change — the run's own
 * description, from its time now; else the form), then, when it is unsafe or could not be checked,
 * a confirmation titled `title` naming its reasons. Resolves to what the request tells the server's
 * check — the reasons the person accepted by their click, and the valve lag assumed — or null when
 * they declined (or an E-STOP closed the question).
 */
export async function confirmedTerms(title, confirmLabel, running = null) {
  let result;
  if (running) {
    try {
      result = await api(rigPath('/gains/check'), { method: 'POST', body: { controller: running.controller, ...termsOf([]) } });
    } catch {
      result = null;
    }
  } else {
    await verdictNow();
    result = analysis ? analysis.result : null;
  }
  // The one gate (gate.js): what is unsafe, or could not be checked, waits for the person's click.
  const acknowledge = await passGate(title, confirmLabel, [{ label: 'these gains', result }]);
  return acknowledge === null ? null : termsOf(acknowledge);
}

function showAnalysis(a) {
  const verdict = $('#stability-verdict');
  const kind = a.verdict;
  // Each `Reason` in words (labels.js); a reason new to this page shows by its name.
  const why = (a.reasons || []).map((r) => labelOf(r)).join('; ');
  verdict.textContent = {
    unsafe: `Unsafe: ${why}.${predictionText(a.prediction)}`,
    caution: `Caution: ${why}.${predictionText(a.prediction)}${dampingText(a)}`,
    ok: 'OK: the margins are fine and the dry run settles onto the reference.',
  }[kind];
  verdict.className = `verdict ${{ unsafe: 'bad', caution: 'warn', ok: 'ok' }[kind]}`;
  verdict.dataset.verdict = kind;
  $('#an-gm').textContent = a.gain_margin_db === null ? '∞' : `${fmt(a.gain_margin_db, 1)} dB`;
  $('#an-pm').textContent = a.phase_margin_deg === null ? '∞' : `${fmt(a.phase_margin_deg, 1)}°`;
  $('#an-dm').textContent = !a.stable ? 'none' : a.delay_margin_s === null ? '∞' : `${fmt(a.delay_margin_s * 1000, 1)} ms`;
  $('#an-xo').textContent = a.crossover_hz === null ? '–' : `${fmt(a.crossover_hz, 2)} Hz`;
  $('#an-ms').textContent = a.sensitivity_peak === null || a.sensitivity_peak === undefined ? '–' : fmt(a.sensitivity_peak, 2);
  $('#an-poles').replaceChildren(...a.poles.map((p) => el('li', { class: p.re >= 0 ? 'bad' : '' },
    `${fmt(p.re, 2)} ${p.im < 0 ? '−' : '+'} ${fmt(Math.abs(p.im), 2)}j`)));
}

/** What a confirmed request tells the server's check: the reasons accepted and the valve lag assumed. */
function termsOf(acknowledge) {
  const [lagMs] = readNumber($('#valve-lag'));
  const terms = { acknowledge };
  if (lagMs !== null) terms.model = { pressure_lag_s: lagMs / 1000 };
  return terms;
}
