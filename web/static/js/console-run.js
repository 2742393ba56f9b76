// The run the console follows on its rig: which one is running, and what happens when it ends (its
// result, metrics and identification shown under the form).

import { $, el, toast, fillMetrics, IDENTIFICATION, waitForRun, setBadge } from './common.js';

/** The rig's running run, while there is one. */
const running = { id: null };
const listeners = [];

/** The running run's id, or null. */
export function runId() {
  return running.id;
}

/** Calls `fn(id)` whenever the followed run changes (null: it ended). */
export function onRunChange(fn) {
  listeners.push(fn);
}

function changed() {
  for (const fn of listeners) fn(running.id);
}

/** Follows run `id` (launched here, or seen running in the rig's status). */
export function follow(id) {
  if (id === running.id) return;
  running.id = id;
  changed();
}

/** The newest run whose result was asked for: an older one's answer, arriving late, is not shown. */
let newestResult = 0;

/**
 * A run has ended (by the status or by its event, whichever comes first): the followed one, or
 * `endedId` (the event's run), which may have started and ended between two status frames.
 */
export function runEnded(endedId = null) {
  const ended = endedId || running.id;
  if (running.id && (!endedId || endedId === running.id)) {
    running.id = null;
    changed();
  }
  if (ended && ended > newestResult) showResult(ended);
}

async function showResult(id) {
  newestResult = Math.max(newestResult, id);
  try {
    const run = await waitForRun(id);
    if (id !== newestResult) return; // a newer run ended meanwhile: "Last run" is that one
    $('#result').hidden = false;
    const link = $('#result-link');
    link.href = `/runs/${run.id}`;
    link.textContent = `run ${run.id}`;
    const reason = run.end_reason && run.end_reason !== run.status ? `: ${run.end_reason}` : '';
    setBadge('result-status', run.status, `${run.status}${reason}`);
    const tbody = $('#result-metrics tbody');
    fillMetrics(tbody, run.metrics);
    if (Object.keys(run.identification || {}).length) {
      const extra = el('tbody');
      fillMetrics(extra, run.identification, IDENTIFICATION);
      tbody.append(...extra.children);
    }
    toast(`Run ${run.id} ${run.status}`);
  } catch (e) {
    toast(`Run ${id}: ${e.message}`, { error: true });
  }
}
