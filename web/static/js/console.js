// The console page: rig status, controller editor with the report's gain tables, the stability
// check, the experiment launcher, E-STOP, and live plots from the rig's WebSocket. The forms are
// built from the API's contract (`contract.js`); each concern is its own module (console-*.js),
// and this one wires them together.

import { $, $$, api, fmt, toast, presets, mayAct, ready } from './common.js';
import { mountQueue } from './queue.js';
import { applyGainsLive, gainsConfirmed, updateApply } from './console-apply.js';
import { command, enqueue, estop, keyboard, launch } from './console-commands.js';
import { buildExperimentForm, buildReferenceFields, keepForm, readReference, restoreForm } from './console-experiment.js';
import { buildControllerForm, controllerKind, loadTable, readController, showGainFields } from './console-gains.js';
import { holdsRig, releaseControl, releaseOnLeave, takeOver, watchControl, zeroRig } from './console-lease.js';
import { connect, watchSilence } from './console-live.js';
import { countGap, draw, makePlots, mark, onSamples, runOver, setDecimation } from './console-plots.js';
import { replaying, startReplay } from './console-replay.js';
import { rig, rateHz } from './console-rig.js';
import { onRunChange } from './console-run.js';
import { analysisKey, analyzeNow, scheduleAnalysis } from './console-stability.js';
import { setSafetyLines, setTrip, showLatest, showRunEnded, showStatus, tripText } from './console-status.js';

window.mlConsole = { analysisKey, holdsRig };

// A run that starts or ends changes who holds the rig (its launcher keeps the lease to its end):
// look again at once rather than at the next poll.
onRunChange(() => watchControl());

/** A gain was edited: mark it, check again, offer Apply during a run. */
function gainsChanged() {
  readController();
  keepForm();
  scheduleAnalysis();
  updateApply();
}

/** The experiment (or the check's model) was edited. */
function experimentChanged() {
  readReference();
  keepForm();
  scheduleAnalysis();
}

function tableLoaded(table) {
  loadTable(table, rig.preset);
  gainsChanged();
}

function onEvent(event) {
  if (event.kind === 'tripped') {
    mark(`trip: ${(event.trip || {}).reason || 'trip'}`, (event.trip || {}).t_s);
    runOver(event); // the scope keeps the run's last window, frozen
    setTrip(event.trip || { reason: event.reason || 'trip' });
    showRunEnded(event.run_id || null); // a trip ends the run: the bar must not say it runs beside TRIPPED
    toast(`Rig tripped: ${tripText(event.trip || { reason: event.reason || 'trip' })}`, { error: true });
  } else if (event.kind === 'trip_cleared') {
    setTrip(null);
  } else if (event.kind === 'estop_input') {
    // Between the once-a-second status frames, at once.
    setSafetyLines({ estop_input: event.open ? 'open' : 'closed' });
    if (event.open) toast('The hardware E-STOP chain opened: the rig is tripped', { error: true });
  } else if (event.kind === 'valve_power') {
    setSafetyLines({ valve_power: event.enabled ? 'enabled' : 'off' });
  } else if (event.kind === 'experiment_ended') {
    mark(`end: ${event.reason}`);
    runOver(event);
    showRunEnded(event.run_id || null);
  } else if (event.kind === 'gains_changed') {
    mark('gains');
    gainsConfirmed();
  }
}

/** The rig's parameters saved from /identify, each else its rig file's, which the stability check
 * then uses (by choice), as the server's pre-flight model does. */
async function loadIdentified(name) {
  const saved = await api(`/rigs/${encodeURIComponent(name)}/parameters`);
  const p = saved.parameters || saved.rig_file ? { ...(saved.rig_file || {}), ...(saved.parameters || {}) } : null;
  rig.identified = p;
  $('#identified-row').hidden = !p;
  if (p) {
    const source = saved.parameters ? `saved ${new Date(saved.saved_at).toLocaleDateString()}` : 'from its rig file';
    const kd = p.kd_nm_per_rad ? `Kd ${fmt(p.kd_nm_per_rad, 2)} N·m/rad` : 'Table 4.1\'s Kd';
    const c = p.c_nm_s_per_rad ? `c ${fmt(p.c_nm_s_per_rad, 3)} N·m·s/rad` : 'Table 4.1\'s c';
    $('#identified-text').textContent = `Use rig ${name}'s identified ${kd}, ${c}`
      + `${p.kc_m3 ? `, Kc ${fmt(p.kc_m3, 4)} m³` : ''} (${source})`;
  }
}

async function selectRig(name) {
  const previous = rig.name;
  rig.name = name;
  localStorage.setItem('muscle-lab.rig', name);
  const described = await api(`/rigs/${encodeURIComponent(name)}`);
  rig.description = described.rig;
  // The zero procedure is a hardware rig's (the simulator has no encoder zero or sensor offsets).
  $('#zero-rig').hidden = !described.rig || described.rig.backend === 'simulator' || !mayAct('operator');
  await loadIdentified(name); // before any stability check runs
  const all = await presets();
  const preset = all[described.muscle] || all['rub-125'];
  const muscleChanged = !rig.preset || rig.preset.id !== preset.id;
  rig.preset = preset;
  $('#valve-lag').value = preset.assumptions.pressure_lag_s * 1000;
  // What this user left on this rig (kept per user and rig), else the report's table.
  if (restoreForm()) {
    gainsChanged();
    experimentChanged();
    toast(`Your last experiment on ${name} restored (Load Table 4.1 or 4.2 for the report's gains)`);
  } else {
    buildReferenceFields();
    if (muscleChanged || previous !== name) tableLoaded(controllerKind() === 'pi_ff' ? '4.2' : '4.1');
  }
  setDecimation(rateHz());
  connect(name, {
    samples: (frame) => { if (!replaying()) { onSamples(frame); showLatest(frame); } }, // a replay draws the archive instead
    status: showStatus,
    event: onEvent,
    gap: countGap,
  });
  watchControl();
  analyzeNow(); // tableLoaded queued one; check now, once
}

async function start() {
  makePlots();
  let doc;
  try {
    doc = await ready();
  } catch (e) {
    toast(`Cannot read the API's contract: ${e.message}`, { error: true });
    return;
  }
  buildControllerForm(doc);
  buildExperimentForm(doc, experimentChanged);
  $('#release-control').addEventListener('click', releaseControl);
  $('#zero-rig').addEventListener('click', zeroRig);
  const refreshQueue = mountQueue($('#queue-panel'), () => rig.name);
  $('#queue-add').addEventListener('click', () => enqueue(refreshQueue));
  $('#take-over').addEventListener('click', takeOver);
  releaseOnLeave();
  $('#viewer-only').hidden = mayAct('operator');
  if (!mayAct('operator')) for (const id of ['#start', '#stop', '#apply-gains', '#clear-trip', '#queue-add']) $(id).disabled = true;
  $('#rig').addEventListener('change', (e) => selectRig(e.target.value));
  $('#controller-kind').addEventListener('change', showGainFields); // the form's input listener checks it
  $$('#controller-form input, #controller-form select').forEach((i) => i.addEventListener('input', gainsChanged));
  $('#valve-lag').addEventListener('input', experimentChanged);
  $('#use-identified').addEventListener('change', experimentChanged);
  $('#ref-kind').addEventListener('change', () => { buildReferenceFields(); experimentChanged(); });
  $('#duration').addEventListener('input', experimentChanged);
  $('#load-table-41').addEventListener('click', () => tableLoaded('4.1'));
  $('#load-table-42').addEventListener('click', () => tableLoaded('4.2'));
  $('#experiment-form').addEventListener('submit', launch);
  $('#controller-form').addEventListener('submit', applyGainsLive);
  $('#stop').addEventListener('click', () => command('stop'));
  $('#clear-trip').addEventListener('click', () => command('clear-trip'));
  $('#window-s').addEventListener('change', () => setDecimation(rateHz()));
  showGainFields();
  buildReferenceFields();
  const saved = localStorage.getItem('muscle-lab.rig');
  const options = $$('#rig option').map((o) => o.value);
  const name = options.includes(saved) ? saved : options[0];
  if (name) {
    $('#rig').value = name;
    selectRig(name).catch((e) => toast(`Rig ${name}: ${e.message}`, { error: true }));
  }
  watchSilence();
  startReplay();
  requestAnimationFrame(draw);
}

// E-STOP answers before anything else loads: the button and the keyboard work even while the
// contract is still being fetched (or could not be).
$('#estop').addEventListener('click', estop);
document.addEventListener('keydown', keyboard);
start();
