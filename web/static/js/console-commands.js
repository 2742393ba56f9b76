// Launching, queueing, Stop, Clear trip and E-STOP (the button and the keyboard); a launch and an
// item queued pass the stability check's gate (`confirmedTerms`) first.

import { $, api, el, fmt, toast, setInvalid } from './common.js';
import { launchedWith } from './console-apply.js';
import { closeDialogs } from './console-dialogs.js';
import { openLoop, readExperiment } from './console-experiment.js';
import { watchControl } from './console-lease.js';
import { clearWindow, setPredicted } from './console-plots.js';
import { rig, rigPath } from './console-rig.js';
import { follow } from './console-run.js';
import { confirmedTerms, lastAnalysis } from './console-stability.js';
import { isTripped } from './console-status.js';

/** Starts the form's experiment on the rig (the experiment form's submit). */
export async function launch(event) {
  event.preventDefault();
  if (isTripped()) return; // Start is disabled; Enter in a field must not get past it
  $('#launch-error').textContent = '';
  const experiment = readExperiment();
  if (!experiment) {
    $('#launch-error').textContent = 'Fix the marked fields first.';
    return;
  }
  const terms = openLoop() || !experiment.controller ? {} : await confirmedTerms('Launch with these gains?', 'Launch anyway');
  if (terms === null) return;
  try {
    const body = { rig: rig.name, mode: 'realtime', ...experiment, ...terms };
    const { run_id: runId } = await api('/experiments', { method: 'POST', body });
    // The run's gains first, so following it offers no Apply for the gains it was launched with.
    launchedWith(experiment.controller);
    follow(runId);
    const analysis = lastAnalysis();
    setPredicted(analysis && analysis.prediction ? analysis.prediction.trace : null);
    clearWindow();
    $('#st-run').replaceChildren(el('a', { href: `/runs/${runId}` }, `run ${runId} running`));
    toast(`Run ${runId} started`);
    watchControl();
  } catch (e) {
    $('#launch-error').textContent = e.message;
    const input = e.field && fieldInput(e.field);
    if (input) { setInvalid(input, e.message); input.focus(); }
  }
}

/** Adds the form's experiment to the rig's queue; `refresh` shows the queue again. */
export async function enqueue(refresh) {
  const experiment = readExperiment();
  if (!experiment) { $('#launch-error').textContent = 'Fix the marked fields first.'; return; }
  // It runs later, unattended: the person accepts its reasons now, or it is not queued.
  const terms = openLoop() || !experiment.controller
    ? {}
    : await confirmedTerms('Add to the queue with these gains? It runs later, unattended.', 'Queue anyway');
  if (terms === null) { toast('Not queued'); return; }
  try {
    const { item_id: item, estimated_s: s } = await api(rigPath('/queue'), { method: 'POST', body: { experiment: { ...experiment, ...terms } } });
    toast(`Queued as item ${item} (${fmt(s, 0)} s)`);
  } catch (e) { $('#launch-error').textContent = e.message; }
  refresh();
}

/** The input a problem's `field` (e.g. `controller.kp`, `reference.period_s`) names. */
function fieldInput(field) {
  const [head, tail] = field.split('.');
  if (head === 'controller' && tail) return $(`#g-${tail}`);
  if (head === 'reference' && tail) return $(`#r-${tail}`);
  if (head === 'duration_s') return $('#duration');
  return null;
}

/** Sends a rig command (`stop`, `clear-trip`, `estop`); an E-STOP not acknowledged raises an alarm. */
export async function command(name) {
  try {
    await api(rigPath(`/${name}`), { method: 'POST' });
    toast(name === 'estop' ? 'E-STOP acknowledged by the core: both muscles to P0' : `${name}: acknowledged by the core`);
    if (name !== 'estop') watchControl();
  } catch (e) {
    if (name === 'estop') {
      // Not delivered, or not acknowledged: the technician must know at once, and act.
      // fetch rejects with a TypeError when nothing answered at all.
      $('#estop-failed-reason').textContent = e instanceof TypeError ? 'the server did not answer (the link is lost)' : e.message;
      $('#estop-failed').showModal();
    } else {
      toast(`${name}: ${e.message}`, { error: true });
    }
  }
}

/** Shift+Esc anywhere, or Esc outside a field, is E-STOP; Esc in a confirmation cancels it. */
export function keyboard(event) {
  if (event.key !== 'Escape') return;
  const inDialog = event.target.closest && event.target.closest('dialog.confirm[open]');
  const inField = event.target.closest && event.target.closest('input, select, textarea, dialog');
  if (event.shiftKey || !inField) {
    event.preventDefault();
    estop();
  } else if (inDialog) {
    // Esc in a confirmation cancels it, as in a modal one.
    event.preventDefault();
    inDialog.close('cancel');
  }
}

/** E-STOP: first of all the command; any confirmation open is closed, declined. */
export function estop() {
  command('estop');
  closeDialogs('estop');
}
