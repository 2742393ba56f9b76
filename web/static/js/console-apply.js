// Gains changed during a run: Apply is offered for valid gains that differ from the run's (nothing
// is sent per keystroke), passes the stability check's gate on the change (the running run's own
// description with those gains, from its time now), and says when the core applied them.

import { $, api, mayAct, tableGains } from './common.js';
import { readController } from './console-gains.js';
import { rig, rigPath } from './console-rig.js';
import { onRunChange, runId } from './console-run.js';
import { confirmedTerms } from './console-stability.js';

/** The running run's gains as JSON (null: not known), and when the core last confirmed a change. */
const applied = { gains: null, confirmedAt: -1 };

onRunChange((id) => {
  if (!id) applied.gains = null;
  else if (applied.gains === null) learnGains(id);
  updateApply();
});

/**
 * A controller as comparable text: its kind and each gain by name, a blank one as the report's
 * table gives it (as the server fills it in), so `{kind: pi}` and Table 4.1 typed out are the same.
 */
function comparable(controller) {
  if (!controller) return null;
  const tabled = rig.preset && (controller.kind === 'pi' || controller.kind === 'pi_ff');
  const defaults = tabled ? tableGains(rig.preset, controller.kind) : {};
  const names = [...new Set([...Object.keys(defaults), ...Object.keys(controller)])].filter((k) => k !== 'kind').sort();
  return JSON.stringify([controller.kind, ...names.map((k) => [k, controller[k] ?? defaults[k] ?? null])]);
}

/** The gains of a run this page did not launch: its last change, else its description's. */
async function learnGains(id) {
  try {
    const run = await api(`/runs/${id}`);
    if (runId() !== id || applied.gains !== null) return;
    const history = run.gain_history || [];
    const controller = history.length ? history[history.length - 1].gains : run.spec && run.spec.controller;
    applied.gains = controller ? comparable(controller) : null;
    updateApply();
  } catch {
    // Not known: Apply stays offered for any valid gains, as before.
  }
}

/** The running run was launched here with `controller` (undefined: open loop). */
export function launchedWith(controller) {
  applied.gains = controller ? comparable(controller) : null;
  updateApply();
}

/** Offers Apply for a change of valid gains during a run. */
export function updateApply() {
  const button = $('#apply-gains');
  const id = runId();
  const controller = readController();
  const changed = !!controller && comparable(controller) !== applied.gains;
  button.hidden = !id;
  button.disabled = !id || !changed || !mayAct('operator');
  if (id && changed) $('#gains-live').textContent = `Changed: not applied to run ${id} until you press Apply (or Enter).`;
  else if (id && $('#gains-live').textContent.startsWith('Changed:')) $('#gains-live').textContent = '';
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
  const terms = await confirmedTerms(`Apply these gains to run ${id}?`, 'Apply anyway', { controller });
  if (terms === null) {
    $('#gains-live').textContent = `Not applied: run ${id} keeps its gains.`;
    return;
  }
  const sentAt = performance.now();
  try {
    await api(rigPath('/gains'), { method: 'PUT', body: { controller, ...terms } });
    applied.gains = comparable(controller);
    updateApply();
    // The core's confirmation (an event on the live socket) may overtake this answer.
    if (applied.confirmedAt < sentAt) $('#gains-live').textContent = `Acknowledged by the core for run ${id}…`;
  } catch (e) {
    $('#gains-live').textContent = `Not applied: ${e.message}`;
  }
}
