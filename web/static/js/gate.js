// The one gate every request that actuates passes, on every page (the console's Start, Apply and
// Add to queue, a realtime sweep from /batches): the pre-flight verdicts on exactly what it sends
// (`POST /analysis`), and when any is unsafe or could not be checked, a confirmation naming the
// verdict and its reasons; only the person's click acknowledges them.

import { fmt } from './common.js';
import { askFirst } from './console-dialogs.js';
import { labelOf } from './labels.js';

/** A stable loop with little margin, in the terms a technician acts on: the extra delay it survives. */
export function dampingText(a) {
  const margins = ['small_gain_margin', 'small_phase_margin', 'high_sensitivity'];
  if (!a.stable || !(a.reasons || []).some((r) => margins.includes(r)) || !a.delay_margin_s) return '';
  return ` Lightly damped: an extra delay of ${fmt(a.delay_margin_s * 1000, 1)} ms makes it unstable.`;
}

/** What the dry run did, in words ('' when it settled). */
export function predictionText(p) {
  if (!p) return '';
  if (p.class === 'sustained_oscillation') return ` The dry run oscillates ${fmt(p.amplitude_deg, 2)}° at ${fmt(p.frequency_hz, 1)} Hz.`;
  if (p.class === 'trips') return ` The dry run trips (${p.limit}) at ${fmt(p.t_s, 2)} s.`;
  if (p.class === 'diverges') return ' The dry run diverges.';
  if (p.class === 'slow') return ' The dry run does not settle within the duration.';
  return '';
}

/** A verdict in words, for a confirmation: its reasons, margins and what the dry run did. */
export function verdictText(result) {
  if (!result) return 'The stability check could not run for these gains.';
  const why = (result.reasons || []).map((r) => labelOf(r)).join('; ');
  const margin = (x, unit, digits) => (x === null || x === undefined ? '∞' : `${fmt(x, digits)}${unit}`);
  const head = { unsafe: 'Unsafe', caution: 'Caution', ok: 'OK' }[result.verdict] || result.verdict;
  const from = result.prediction && result.prediction.from_s > 0
    ? ` Judged on the running run from its time now (t = ${fmt(result.prediction.from_s, 1)} s).` : '';
  return `${head}${why ? `: ${why}` : ''}.${from}${predictionText(result.prediction)}${dampingText(result)} `
    + `Gain margin ${margin(result.gain_margin_db, ' dB', 1)}, phase margin ${margin(result.phase_margin_deg, '°', 1)}, `
    + `Ms ${result.sensitivity_peak ? fmt(result.sensitivity_peak, 2) : '–'}.`;
}

/**
 * What the gate makes of the checks of a request's experiments (`{label, result}`, result null
 * when the check could not run): whether it must ask, the confirmation's text (each experiment that
 * is not OK, named by its label when there are several), and the reasons a click acknowledges.
 */
export function gateOf(checks) {
  // A caution is shown and recorded with the run; what is unsafe, or could not be checked, waits for a click.
  const flagged = checks.filter(({ result }) => !result || !['ok', 'caution'].includes(result.verdict));
  const reasons = [...new Set(flagged.flatMap(({ result }) => (result ? result.reasons || [] : [])))];
  const text = flagged.length === 1 && checks.length === 1
    ? verdictText(flagged[0].result)
    : `${flagged.length} of ${checks.length} experiments are not safe to run. `
      + flagged.map(({ label, result }) => `${label}: ${verdictText(result)}`).join(' ');
  return { ask: flagged.length > 0, text, reasons };
}

/**
 * Passes the gate: resolves to the reasons the person accepted by their click ([] when nothing
 * needed asking), or null when they declined (or an E-STOP closed the question).
 */
export async function passGate(title, confirmLabel, checks) {
  const gate = gateOf(checks);
  if (!gate.ask) return [];
  if (!await askFirst(title, gate.text, confirmLabel)) return null;
  return gate.reasons;
}
