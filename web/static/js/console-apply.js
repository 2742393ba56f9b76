// Gains changed during a run: Apply is offered for valid gains that differ from the run's (nothing
// is sent per keystroke), passes the stability check's gate on the running run's own description
// with those gains, and says when the core applied them.

import { $, api, mayAct } from './common.js';
import { readController } from './console-gains.js';
import { rigPath } from './console-rig.js';
import { onRunChange, runId } from './console-run.js';
import { confirmedTerms } from './console-stability.js';

/** The running run's gains as JSON (null: not known), and when the core last confirmed a change. */
const applied = { gains: null, confirmedAt: -1 };

onRunChange((id) => {
  if (!id) applied.gains = null;
  updateApply();
});

/** The running run was launched here with `controller` (undefined: open loop). */
export function launchedWith(controller) {
  applied.gains = controller ? JSON.stringify(controller) : null;
  updateApply();
}

/** Offers Apply for a change of valid gains during a run. */
export function updateApply() {
  const button = $('#apply-gains');
  const id = runId();
  const controller = readController();
  const changed = !!controller && JSON.stringify(controller) !== applied.gains;
  button.hidden = !id;
  button.disabled = !id || !changed || !mayAct('operator');
  if (id && changed) $('#gains-live').textContent = `Changed: not applied to run ${id} until you press Apply (or Enter).`;
}

/** The core applied new gains (its event on the live socket). */
export function gainsConfirmed() {
  applied.confirmedAt = performance.now();
  $('#gains-live').textContent = `New gains applied by the core at ${new Date().toLocaleTimeString()} (bumpless).`;
}

/** Sends the form's gains to the running run (the controller form's submit). */
export async function applyGainsLive(event) {
  if (event) event.preventDefault();
  const controller = readController();
  const id = runId();
  if (!controller || !id || $('#apply-gains').disabled) return;
  let spec;
  try {
    ({ spec } = await api(`/runs/${id}`));
  } catch (e) {
    $('#gains-live').textContent = `Not applied: cannot read run ${id} to check these gains on it: ${e.message}`;
    return;
  }
  const terms = await confirmedTerms(`Apply these gains to run ${id}?`, 'Apply anyway', { spec, controller });
  if (terms === null) {
    $('#gains-live').textContent = `Not applied: run ${id} keeps its gains.`;
    return;
  }
  const sentAt = performance.now();
  try {
    await api(rigPath('/gains'), { method: 'PUT', body: { controller, ...terms } });
    applied.gains = JSON.stringify(controller);
    updateApply();
    // The core's confirmation (an event on the live socket) may overtake this answer.
    if (applied.confirmedAt < sentAt) $('#gains-live').textContent = `Acknowledged by the core for run ${id}…`;
  } catch (e) {
    $('#gains-live').textContent = `Not applied: ${e.message}`;
  }
}
