// The console page: rig status, controller editor with the report's gain tables, the stability
// check, the experiment launcher, E-STOP, and live plots from the rig's WebSocket.

import {
  $, $$, api, el, fmt, toast, presets, fillMetrics, IDENTIFICATION, setInvalid, readNumber, readNumberList, waitForRun, setBadge, LAW_GAINS, tableGains, me, mayAct,
} from './common.js';
import { mountQueue } from './queue.js';
import { signalPlots, SIGNAL_PLOTS, LiveWindow, PREDICTED, predictedAt, addScopeTools } from './plots.js';

/** Reference kinds → their parameters: [name, label, unit, default, {min, max, optional, text}]. */
const REFERENCES = {
  step: { duration: 3, params: [['amplitude_deg', 'Amplitude', '°', 5, { angle: true }], ['delay_s', 'Delay', 's', 0, { min: 0 }]] },
  sine: { duration: 6, params: [['amplitude_deg', 'Amplitude', '°', 5, { angle: true }], ['period_s', 'Period', 's', 2, { min: 0.01 }], ['offset_deg', 'Offset', '°', 0, { angle: true }]] },
  ramp: { duration: 3, params: [['amplitude_deg', 'Final angle', '°', 5, { angle: true }], ['slope_deg_per_s', 'Slope', '°/s', 10, { min: 0.001 }], ['delay_s', 'Delay', 's', 0, { min: 0 }]] },
  square: { duration: 6, params: [['amplitude_deg', 'Amplitude', '°', 5, { angle: true }], ['period_s', 'Period', 's', 2, { min: 0.01 }]] },
  chirp: { duration: 10, params: [['amplitude_deg', 'Amplitude', '°', 3, { angle: true }], ['f0_hz', 'Start frequency', 'Hz', 0.2, { min: 0.001 }], ['f1_hz', 'End frequency', 'Hz', 2, { min: 0.001 }], ['sweep_s', 'Sweep time', 's, blank = duration', '', { min: 0.01, optional: true }]] },
  free_vibration: { duration: 3, openLoop: true, params: [['initial_deg', 'Release angle', '°', 10, { angle: true }]] },
  static: { duration: 7, openLoop: true, params: [['dp_psi', 'ΔP steps', 'psi, comma-separated', '-4, -2, 2, 4', { text: true }], ['hold_s', 'Hold per step', 's', 1.5, { min: 0.05 }]] },
};
const PLOTTED_POINTS = 2000;

const ui = {
  /** The rig's running run, while there is one. */
  rig: null, description: null, preset: null, runId: null,
  /** The last stability check: {key: the request as JSON, result}. */
  analysis: null, socket: null, reconnectMs: 500, gainsConfirmedAt: -1, identified: null,
  /** The running run's gains as JSON (null: not known), so Apply is offered only for a change. */
  appliedGains: null,
  /** A hardware rig's E-STOP chain is open (Clear trip waits for it). */
  chainOpen: false,
};
/** Live plot figures the page exposes (the E2E tests and the closing note read them). */
const live = window.mlLive = { frames: 0, samplesReceived: 0, pointsPlotted: 0, redraws: 0, fps: 0, gaps: 0, predictedPoints: 0 };

// ---------------------------------------------------------------- status

function showStatus(rig) {
  if (rig.connected !== undefined) {
    // A core silent past its watchdog is connected but its values are old: say so, and how old.
    const stale = rig.connected && rig.stale === true;
    const dd = $('#st-connected');
    dd.textContent = !rig.connected ? 'disconnected'
      : stale ? `core silent ${fmt((rig.state_age_ms || 0) / 1000, 1)} s (values stale)` : 'connected';
    dd.className = rig.connected && !stale ? 'ok' : 'bad';
    document.body.classList.toggle('core-stale', stale);
    if (stale) return;
  }
  if ('role' in rig) {
    const observing = rig.role === 'observer';
    $('#observing').hidden = !observing;
    if (observing) { $('#st-connected').textContent = 'observing only'; $('#st-connected').className = 'bad'; }
  }
  if (rig.muscle) $('#st-muscle').textContent = rig.muscle.toUpperCase();
  if (rig.loop && rig.loop.ticks) {
    const rate = ui.description ? `${fmt(ui.description.rate_hz, 0)} Hz` : '';
    const jitter = rig.loop.period_p99_us - 1e6 / (ui.description ? ui.description.rate_hz : 1000);
    const periodUs = 1e6 / (ui.description ? ui.description.rate_hz : 1000);
    // Wake-ups late by more than a tenth of the period are worth a warning: the loop is starved.
    const late = rig.loop.p99_us > 0.1 * periodUs;
    $('#st-loop').textContent = `${rate} · jitter p99 ${fmt(jitter, 0)} µs · overruns ${rig.loop.overruns}${late ? ` · ⚠ late wake-ups (p99 ${fmt(rig.loop.p99_us, 0)} µs)` : ''}`;
    $('#st-loop').className = late ? 'warn' : '';
  }
  const state = rig.state;
  if (state) {
    $('#st-theta').textContent = `${fmt(state.theta_deg, 2)}°`;
    $('#st-pressures').textContent = `${fmt(state.p1_psi, 1)} / ${fmt(state.p2_psi, 1)} psi`;
    setTrip(state.trip);
    setSafetyLines({ estop_input: state.estop_input || null, valve_power: state.valve_power || null });
  }
  if ('running_run' in rig) {
    const now = rig.running_run;
    if (!now) runEnded();
    else if (now !== ui.runId) { ui.runId = now; updateApply(); }
    $('#st-run').replaceChildren(now ? el('a', { href: `/runs/${now}` }, `run ${now} running`) : 'none');
  }
}

/** The run this page followed has ended (by the status or by its event, whichever comes first). */
function runEnded() {
  if (!ui.runId) return;
  const ended = ui.runId;
  ui.runId = null;
  ui.appliedGains = null;
  updateApply();
  showResult(ended);
}

function setTrip(trip) {
  const dd = $('#st-trip');
  dd.textContent = trip ? `TRIPPED: ${tripText(trip)}` : 'armed';
  dd.className = trip ? 'bad' : 'ok';
  document.body.classList.toggle('tripped', !!trip);
  $('#clear-trip').hidden = !trip;
  // A tripped rig refuses starts: say so first, rather than asking about gains.
  ui.tripped = !!trip;
  $('#start').disabled = !!trip || !mayAct('operator');
  $('#start').title = trip ? 'The rig is tripped: clear the trip first' : '';
  $('#launch-error').textContent = trip ? `Rig tripped (${tripText(trip)}): clear the trip before starting.` : '';
}

/**
 * A hardware rig's safety lines, when its rig file wires them (null otherwise; a key left out is
 * left as shown): the E-STOP chain (`estop_input`: closed, or open, an alarm) and the valves' power
 * relay the core drives (`valve_power`: enabled, off). Clear trip waits for the chain to close; the
 * core refuses it anyway.
 */
function setSafetyLines(lines) {
  if ('estop_input' in lines) {
    const chain = lines.estop_input;
    const open = chain === 'open';
    $('#st-estop-chip').hidden = !chain;
    $('#st-estop').textContent = open ? 'OPEN' : 'closed';
    $('#st-estop').className = open ? 'bad' : 'ok';
    $('#estop-open').hidden = !open;
    document.body.classList.toggle('estop-open', open);
    if (open !== !!ui.chainOpen) {
      ui.chainOpen = open;
      $('#clear-trip').disabled = open || !mayAct('operator');
      $('#clear-trip').title = open ? 'The hardware E-STOP chain is open: release the E-STOP button first' : '';
    }
  }
  if ('valve_power' in lines) {
    const power = lines.valve_power;
    $('#st-power-chip').hidden = !power;
    $('#st-power').textContent = power === 'enabled' ? 'on' : 'off';
    $('#st-power').className = power === 'enabled' ? 'ok' : 'warn';
  }
}

function tripText(trip) {
  const reason = typeof trip.reason === 'string' ? trip.reason : JSON.stringify(trip.reason);
  return trip.limit ? `${reason} (${fmt(trip.value, 2)} > ${fmt(trip.limit, 2)})` : reason;
}

async function showResult(runId) {
  try {
    const run = await waitForRun(runId);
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
    toast(`Run ${runId}: ${e.message}`, { error: true });
  }
}

// ---------------------------------------------------------------- controller and stability

function controllerKind() { return $('#controller-kind').value; }

function showGainFields() {
  const ff = controllerKind() === 'pi_ff';
  $$('.field.ff').forEach((f) => { f.hidden = !ff; });
}

function loadTable(table) {
  if (!ui.preset) return;
  const kind = table === '4.1' ? 'pi' : 'pi_ff';
  $('#controller-kind').value = kind;
  for (const [name, value] of Object.entries(tableGains(ui.preset, kind))) $(`#g-${name}`).value = value;
  showGainFields();
  toast(`Table ${table} gains for ${ui.preset.id.toUpperCase()} loaded`);
  gainsChanged();
}

/** The controller as the API takes it, or null with the inputs marked when one is invalid. */
function readController() {
  const kind = controllerKind();
  const spec = { kind };
  let ok = true;
  for (const name of LAW_GAINS[kind]) {
    const input = $(`#g-${name}`);
    const [value, error] = readNumber(input);
    setInvalid(input, error);
    if (error) ok = false; else spec[name] = value;
  }
  if (kind === 'pi_ff') spec.error_against = $('#g-error_against').value;
  return ok ? spec : null;
}

function referenceKind() { return $('#ref-kind').value; }

function buildReferenceFields() {
  const kind = referenceKind();
  const box = $('#ref-params');
  box.replaceChildren();
  const maxAngle = ui.description ? ui.description.max_angle_deg : 20;
  for (const [name, label, unit, value, opts] of REFERENCES[kind].params) {
    const id = `r-${name}`;
    const input = opts.text
      ? el('input', { id, name, type: 'text', value, required: true })
      : el('input', { id, name, type: 'text', value, inputmode: 'decimal', autocomplete: 'off', required: !opts.optional,
        min: opts.angle ? -maxAngle : opts.min, max: opts.angle ? maxAngle : opts.max });
    input.addEventListener('input', experimentChanged);
    box.append(el('div', { class: 'field' }, el('label', { for: id }, `${label} `, el('span', { class: 'unit' }, unit)),
      input, el('span', { class: 'invalid', id: `${id}-error`, 'aria-live': 'polite' })));
  }
  $('#duration').value = REFERENCES[kind].duration;
  const open = !!REFERENCES[kind].openLoop;
  $('#controller-form').classList.toggle('muted', open);
}

/** The reference as the API takes it, or null with the inputs marked. */
function readReference() {
  const kind = referenceKind();
  const spec = { kind };
  let ok = true;
  for (const [name, , , , opts] of REFERENCES[kind].params) {
    const input = $(`#r-${name}`);
    if (opts.text) {
      const [values, error] = readNumberList(input);
      setInvalid(input, error);
      if (error) ok = false; else spec[name] = values;
      continue;
    }
    const [value, error] = readNumber(input);
    setInvalid(input, error);
    if (error) ok = false; else if (value !== null) spec[name] = value;
  }
  return ok ? spec : null;
}

function readExperiment() {
  const reference = readReference();
  const durationInput = $('#duration');
  const [duration, error] = readNumber(durationInput);
  setInvalid(durationInput, error);
  const open = REFERENCES[referenceKind()].openLoop;
  const controller = open ? undefined : readController();
  if (!reference || error || (!open && !controller)) return null;
  const body = { reference, duration_s: duration };
  if (controller) body.controller = controller;
  return body;
}

let analysisTimer = null;

/** The verdict on screen no longer answers the form: say so at once, and check again shortly. */
function scheduleAnalysis() {
  const verdict = $('#stability-verdict');
  verdict.dataset.verdict = 'pending';
  verdict.dataset.key = '';
  verdict.className = 'verdict';
  verdict.textContent = 'Checking these gains…';
  clearTimeout(analysisTimer);
  analysisTimer = setTimeout(analyze, 200);
}

function gainsChanged() {
  readController();
  scheduleAnalysis();
  updateApply();
}

/** During a run, Apply is offered for valid gains that differ from the run's; nothing is sent per keystroke. */
function updateApply() {
  const button = $('#apply-gains');
  const controller = readController();
  const changed = !!controller && JSON.stringify(controller) !== ui.appliedGains;
  button.hidden = !ui.runId;
  button.disabled = !ui.runId || !changed || !mayAct('operator');
  if (ui.runId && changed) $('#gains-live').textContent = `Changed: not applied to run ${ui.runId} until you press Apply (or Enter).`;
}

/**
 * Asks before a risky action; resolves true if the technician confirms. The dialog is not modal
 * (a modal one makes the rest of the page inert, E-STOP included): a backdrop below it and below
 * E-STOP catches every other click, Esc cancels, and E-STOP closes it as "estop".
 */
async function askFirst(title, text, confirmLabel) {
  const dialog = $('#unstable-dialog');
  $('#unstable-title').textContent = title;
  $('#unstable-text').textContent = text;
  $('#launch-anyway').textContent = confirmLabel;
  dialog.returnValue = '';
  $('#dialog-backdrop').hidden = false;
  dialog.show();
  dialog.querySelector('[autofocus]')?.focus();
  const choice = await new Promise((resolve) => dialog.addEventListener('close', () => resolve(dialog.returnValue), { once: true }));
  $('#dialog-backdrop').hidden = true;
  return choice === 'confirm';
}

/** Closes every open confirmation as declined (an E-STOP was pressed). */
function closeDialogs(why) {
  for (const dialog of document.querySelectorAll('dialog.confirm[open]')) dialog.close(why);
  $('#dialog-backdrop').hidden = true;
}

/** The verdict on the form as it is now ('ok', 'caution', 'unsafe' or 'unknown'). */
async function verdictNow() {
  if (!ui.analysis || ui.analysis.key !== analysisKey()) await analyze();
  return ui.analysis ? classify(ui.analysis.result) : 'unknown';
}

function verdictText(kind) {
  return kind === 'unknown'
    ? 'The stability check could not run for these gains.'
    : `${$('#stability-verdict').textContent} Gain margin ${$('#an-gm').textContent}, phase margin ${$('#an-pm').textContent}.`;
}

function experimentChanged() {
  readReference();
  scheduleAnalysis();
}

async function applyGainsLive(event) {
  if (event) event.preventDefault();
  const controller = readController();
  if (!controller || !ui.runId || $('#apply-gains').disabled) return;
  const runId = ui.runId;
  const kind = await verdictNow();
  if (kind !== 'ok'
    && !await askFirst(`Apply these gains to run ${runId}?`, verdictText(kind), 'Apply anyway')) {
    $('#gains-live').textContent = `Not applied: run ${runId} keeps its gains.`;
    return;
  }
  const sentAt = performance.now();
  try {
    await api(`/rigs/${ui.rig}/gains`, { method: 'PUT', body: { controller, ...checkTerms() } });
    ui.appliedGains = JSON.stringify(controller);
    updateApply();
    // The core's confirmation (an event on the live socket) may overtake this answer.
    if (ui.gainsConfirmedAt < sentAt) $('#gains-live').textContent = `Acknowledged by the core for run ${runId}…`;
  } catch (e) {
    $('#gains-live').textContent = `Not applied: ${e.message}`;
  }
}

function analysisBody() {
  const experiment = readExperiment();
  if (!experiment || !ui.preset || !experiment.controller) return null;
  const [lagMs, lagError] = readNumber($('#valve-lag'));
  if (lagError) return null;
  const body = { muscle: ui.preset.id, ...experiment, plant: {} };
  if (lagMs !== null) body.plant.pressure_lag_s = lagMs / 1000;
  if (ui.identified && $('#use-identified').checked) {
    for (const key of ['kd_nm_per_rad', 'c_nm_s_per_rad', 'kc_m3']) {
      if (ui.identified[key]) body.plant[key] = ui.identified[key];
    }
  }
  if (ui.description) body.rate_hz = ui.description.rate_hz;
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
  if (REFERENCES[referenceKind()].openLoop) {
    ui.analysis = null;
    answer('open_loop', 'Open loop: no controller to check.', 'verdict');
    return;
  }
  const body = analysisBody();
  if (!body) {
    ui.analysis = null;
    answer('invalid', 'Fix the marked fields to check stability.', 'verdict warn');
    return;
  }
  try {
    const analysis = await api('/analysis', { method: 'POST', body });
    if (key !== analysisKey()) return; // a newer edit is on its way
    ui.analysis = { key, result: analysis };
    showAnalysis(analysis);
    verdict.dataset.key = key;
  } catch (e) {
    if (key !== analysisKey()) return;
    ui.analysis = null;
    answer('error', `Cannot analyse: ${e.message}`, 'verdict bad');
  }
}

/**
 * The form the stability check answers, as text: the verdict carries it (`data-key`), so a reader
 * (or a test) can tell a verdict on the gains now shown from one on the gains before.
 */
function analysisKey() {
  return REFERENCES[referenceKind()].openLoop ? 'open loop' : JSON.stringify(analysisBody());
}
window.mlConsole = { analysisKey };

/** The server's verdict on the form: 'ok', 'caution' or 'unsafe' (its thresholds, the same it enforces). */
function classify(a) {
  return a.verdict;
}

/** What each reason means, for the verdict line. */
const REASONS = {
  unstable_linear: 'the linearized loop is unstable',
  sustained_oscillation: 'the dry run keeps oscillating',
  diverges: 'the dry run diverges',
  trips_envelope: 'the dry run trips the safety envelope',
  saturated: 'the valves saturate much of the time',
  slow: 'it does not settle within the duration',
  small_gain_margin: 'the gain margin is small',
  small_phase_margin: 'the phase margin is small',
};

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
  const kind = classify(a);
  const why = (a.reasons || []).map((r) => REASONS[r] || r).join('; ');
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
function checkTerms() {
  const [lagMs] = readNumber($('#valve-lag'));
  const terms = { acknowledge: ui.analysis ? ui.analysis.result.reasons : [] };
  if (lagMs !== null) terms.model = { pressure_lag_s: lagMs / 1000 };
  return terms;
}

// ---------------------------------------------------------------- launch, stop, E-STOP

async function launch(event) {
  event.preventDefault();
  if (ui.tripped) return; // Start is disabled; Enter in a field must not get past it
  $('#launch-error').textContent = '';
  const experiment = readExperiment();
  if (!experiment) {
    $('#launch-error').textContent = 'Fix the marked fields first.';
    return;
  }
  if (!REFERENCES[referenceKind()].openLoop) {
    const kind = await verdictNow();
    if (kind !== 'ok' && !await askFirst('Launch with these gains?', verdictText(kind), 'Launch anyway')) return;
  }
  try {
    const body = { rig: ui.rig, mode: 'realtime', ...experiment, ...(experiment.controller ? checkTerms() : {}) };
    const { run_id: runId } = await api('/experiments', { method: 'POST', body });
    ui.runId = runId;
    ui.predicted = ui.analysis && ui.analysis.result.prediction ? ui.analysis.result.prediction.trace : null;
    ui.appliedGains = experiment.controller ? JSON.stringify(experiment.controller) : null;
    updateApply();
    liveWindow.clear();
    $('#st-run').replaceChildren(el('a', { href: `/runs/${runId}` }, `run ${runId} running`));
    toast(`Run ${runId} started`);
    watchControl();
  } catch (e) {
    $('#launch-error').textContent = e.message;
    const input = e.field && fieldInput(e.field);
    if (input) { setInvalid(input, e.message); input.focus(); }
  }
}

/** The input a problem's `field` (e.g. `controller.kp`, `reference.period_s`) names. */
function fieldInput(field) {
  const [head, tail] = field.split('.');
  if (head === 'controller' && tail) return $(`#g-${tail}`);
  if (head === 'reference' && tail) return $(`#r-${tail}`);
  if (head === 'duration_s') return $('#duration');
  return null;
}

async function command(name) {
  try {
    await api(`/rigs/${ui.rig}/${name}`, { method: 'POST' });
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

function keyboard(event) {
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
function estop() {
  command('estop');
  closeDialogs('estop');
}

// ---------------------------------------------------------------- live plots

const LIVE_PLOTS = ['angle', 'error', 'pressure'];
/** The live window's columns: every live plot's, in order. */
const COLUMNS = LIVE_PLOTS.flatMap((name) => SIGNAL_PLOTS[name].columns);
const liveWindow = new LiveWindow(COLUMNS.length, 40000);
let plots = null;
let dirty = false;
let lastT = -Infinity;
let decimation = 1;
let skip = 0;

/** Marks on the live plots, in run time: gain changes, trips, the end ({t_s, label}). */
let liveMarkers = [];

function mark(label, t) {
  liveMarkers.push({ t_s: Number.isFinite(t) ? t : lastT, label });
  dirty = true;
}

function makePlots() {
  plots = signalPlots(LIVE_PLOTS, { live: true, markers: () => liveMarkers });
  LIVE_PLOTS.forEach((name, i) => addScopeTools(document.getElementById(`plot-${name}`), plots[i].plot, name, 'live'));
}

function windowSeconds() { return Number($('#window-s').value); }

function setDecimation() {
  const rate = ui.description ? ui.description.rate_hz : 1000;
  decimation = Math.max(1, Math.ceil((rate * windowSeconds()) / PLOTTED_POINTS));
}

function onSamples(frame) {
  live.frames += 1;
  const t = frame.t_s;
  if (!t || !t.length) return;
  if (t[0] < lastT) { liveWindow.clear(); liveMarkers = []; } // a new run restarts its clock
  const columns = COLUMNS.map((c) => frame[c] || []);
  const values = new Array(COLUMNS.length);
  // The rig at rest comes 20 times a second: every reading is drawn; a run's ticks are thinned.
  const thin = frame.run_id === null || frame.run_id === undefined ? 1 : decimation;
  for (let i = 0; i < t.length; i += 1) {
    live.samplesReceived += 1;
    skip += 1;
    if (skip < thin) continue;
    skip = 0;
    for (let c = 0; c < COLUMNS.length; c += 1) values[c] = columns[c][i];
    liveWindow.push(t[i], values);
  }
  lastT = t[t.length - 1];
  dirty = true;
}

let fpsWindowStart = performance.now();
let fpsRedraws = 0;

function draw(now) {
  if (dirty && plots && !$('#pause-plots').checked) {
    dirty = false;
    const [ts, ...columns] = liveWindow.view(windowSeconds());
    // The launch's predicted θ, dashed, from the first frame (the frames carry no such column).
    const predicted = predictedAt(ui.predicted, ts);
    columns[COLUMNS.indexOf(PREDICTED)] = predicted;
    live.predictedPoints = predicted.reduce((n, v) => n + (v === null ? 0 : 1), 0);
    let next = 0;
    for (const { plot, columns: names } of plots) {
      plot.setData([ts, ...columns.slice(next, next + names.length)]);
      next += names.length;
    }
    live.redraws += 1;
    live.pointsPlotted = ts.length;
    fpsRedraws += 1;
  }
  if (now - fpsWindowStart >= 1000) {
    live.fps = Math.round((fpsRedraws * 1000) / (now - fpsWindowStart));
    fpsRedraws = 0;
    fpsWindowStart = now;
    $('#plot-stats').textContent = `${live.fps} frames/s · ${live.pointsPlotted} points shown · ${live.samplesReceived} samples received`;
  }
  requestAnimationFrame(draw);
}

// ---------------------------------------------------------------- replay of an archived run

/** `/?replay=ID`: the plots play run ID back from the archive (labelled so), the rig stays live. */
const replay = { id: Number(new URLSearchParams(location.search).get('replay')) || null, socket: null, paused: false, duration: 0 };

function replaySend(message) {
  if (replay.socket && replay.socket.readyState === WebSocket.OPEN) replay.socket.send(JSON.stringify(message));
}

async function startReplay() {
  if (!replay.id) return;
  $('#replay-banner').hidden = false;
  $('#replay-run').textContent = `run ${replay.id}`;
  $('#replay-run').href = `/runs/${replay.id}`;
  document.body.classList.add('replaying');
  // The run's prediction and its events (trips, gain changes) on the plots, as when it ran.
  try {
    const run = await api(`/runs/${replay.id}`);
    const check = (run.events || []).find((e) => e.kind === 'preflight' && e.body && e.body.trace);
    ui.predicted = check ? check.body.trace : null;
    for (const e of run.events || []) if (e.body && Number.isFinite(e.body.t_s)) mark(e.kind.replace('_', ' '), e.body.t_s);
  } catch (e) { toast(`Run ${replay.id}: ${e.message}`, { error: true }); }
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const speed = $('#replay-speed').value;
  const socket = new WebSocket(`${scheme}://${location.host}/api/v1/runs/${replay.id}/replay?speed=${speed}&loop=true`);
  replay.socket = socket;
  socket.onmessage = (message) => {
    const frame = JSON.parse(message.data);
    if (frame.type === 'samples') { onSamples(frame); $('#replay-seek').value = frame.t_s[frame.t_s.length - 1]; }
    else if (frame.type === 'replay') {
      replay.duration = frame.duration_s;
      $('#replay-seek').max = frame.duration_s;
      replay.paused = frame.state === 'paused';
      $('#replay-toggle').textContent = replay.paused ? 'Play' : 'Pause';
      $('#replay-state').textContent = `${frame.state} at ${frame.speed}×`;
      $('#replay-banner').dataset.state = frame.state;
      if (frame.state === 'looped' || frame.position_s < lastT) { liveWindow.clear(); lastT = -Infinity; }
    } else if (frame.type === 'error') toast(frame.detail, { error: true });
  };
  socket.onclose = () => { $('#replay-state').textContent = 'ended'; };
  $('#replay-toggle').addEventListener('click', () => replaySend({ type: replay.paused ? 'play' : 'pause' }));
  $('#replay-speed').addEventListener('change', (e) => replaySend({ type: 'speed', speed: Number(e.target.value) }));
  $('#replay-seek').addEventListener('change', (e) => { liveWindow.clear(); lastT = -Infinity; replaySend({ type: 'seek', t_s: Number(e.target.value) }); });
}

function connect() {
  if (ui.socket) ui.socket.close();
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const socket = new WebSocket(`${scheme}://${location.host}/api/v1/rigs/${encodeURIComponent(ui.rig)}/live?fps=60`);
  ui.socket = socket;
  socket.onopen = () => { ui.reconnectMs = 500; };
  socket.onmessage = (message) => {
    ui.lastFrameAt = performance.now();
    setLinkLost(false);
    const frame = JSON.parse(message.data);
    if (frame.type === 'samples') { if (!replay.id) onSamples(frame); } // a replay draws the archive instead
    else if (frame.type === 'status') showStatus(frame.rig);
    else if (frame.type === 'event') onEvent(frame.event);
    else if (frame.type === 'gap') live.gaps += frame.dropped_samples;
  };
  socket.onclose = () => {
    if (ui.socket !== socket) return;
    setLinkLost(true);
    $('#st-connected').textContent = 'reconnecting…';
    $('#st-connected').className = 'warn';
    setTimeout(connect, ui.reconnectMs);
    ui.reconnectMs = Math.min(ui.reconnectMs * 2, 8000);
  };
}

/** Status frames come every second: this much silence means the link is gone even if no close came. */
const SILENCE_MS = 2500;

/**
 * The link to the server is lost (or back): every live value greys out and reads stale, and a
 * banner says so, and that the rig's core makes the rig safe on its own watchdog.
 */
function setLinkLost(lost) {
  if (document.body.classList.contains('link-lost') === lost) return;
  document.body.classList.toggle('link-lost', lost);
  $('#link-lost').hidden = !lost;
  for (const dd of $$('#rig-status dd')) dd.dataset.stale = lost ? 'true' : 'false';
}

function watchSilence() {
  if (ui.lastFrameAt && performance.now() - ui.lastFrameAt > SILENCE_MS) setLinkLost(true);
}

function onEvent(event) {
  if (event.kind === 'tripped') {
    mark(`trip: ${(event.trip || {}).reason || 'trip'}`, (event.trip || {}).t_s);
    setTrip(event.trip || { reason: event.reason || 'trip' });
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
    live.markers = liveMarkers.length;
    runEnded();
  } else if (event.kind === 'gains_changed') {
    mark('gains');
    ui.gainsConfirmedAt = performance.now();
    $('#gains-live').textContent = `New gains applied by the core at ${new Date().toLocaleTimeString()} (bumpless).`;
  }
}

// ---------------------------------------------------------------- start

/** The rig's parameters saved from /identify, each else its rig file's, which the stability check
 * then uses (by choice), as the server's pre-flight model does. */
async function loadIdentified(name) {
  const saved = await api(`/rigs/${encodeURIComponent(name)}/parameters`);
  const p = saved.parameters || saved.rig_file ? { ...(saved.rig_file || {}), ...(saved.parameters || {}) } : null;
  ui.identified = p;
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
  ui.rig = name;
  localStorage.setItem('muscle-lab.rig', name);
  const rig = await api(`/rigs/${encodeURIComponent(name)}`);
  ui.description = rig.rig;
  // The zero procedure is a hardware rig's (the simulator has no encoder zero or sensor offsets).
  $('#zero-rig').hidden = !rig.rig || rig.rig.backend === 'simulator' || !mayAct('operator');
  await loadIdentified(name); // before any stability check runs
  const all = await presets();
  const preset = all[rig.muscle] || all['rub-125'];
  const muscleChanged = !ui.preset || ui.preset.id !== preset.id;
  ui.preset = preset;
  $('#valve-lag').value = preset.assumptions.pressure_lag_s * 1000;
  buildReferenceFields();
  if (muscleChanged) loadTable(controllerKind() === 'pi_ff' ? '4.2' : '4.1');
  setDecimation();
  connect();
  watchControl();
  clearTimeout(analysisTimer); // loadTable queued one; check now, once
  analyze();
}

// ---------------------------------------------------------------- who controls the rig

/** The rig's lease as last seen ({holder, ...} or null), and the server's silence timeout. */
const control = { lease: null, timeoutS: 30, timer: null };

function holdsRig() { return !!control.lease && control.lease.holder === (me() || {}).name; }

function showControl() {
  const lease = control.lease;
  const mine = holdsRig();
  $('#st-control').textContent = !lease ? 'free: your first action takes it' : mine ? 'you' : `${lease.holder} (since ${new Date(lease.since).toLocaleTimeString()})`;
  $('#held').hidden = !lease || mine;
  if (lease && !mine) $('#held-by').textContent = lease.holder;
  $('#release-control').hidden = !mine;
  $('#take-over').hidden = !lease || mine || !mayAct('admin');
  const others = !!lease && !mine;
  for (const id of ['#start', '#stop', '#clear-trip']) $(id).classList.toggle('held', others);
}

/** The console's heartbeat: while this user holds the rig it renews the lease; it shows who does. */
async function watchControl() {
  clearTimeout(control.timer);
  if (!ui.rig) return;
  try {
    const state = await api(`/rigs/${encodeURIComponent(ui.rig)}/lease`);
    control.timeoutS = state.timeout_s;
    control.lease = state.lease;
    if (holdsRig() && mayAct('operator')) control.lease = await api(`/rigs/${encodeURIComponent(ui.rig)}/lease`, { method: 'POST' });
  } catch (e) {
    if (e.status === 409) control.lease = { holder: e.problem.holder, since: new Date().toISOString() };
  }
  showControl();
  control.timer = setTimeout(watchControl, Math.min(10, Math.max(0.5, control.timeoutS / 3)) * 1000);
}

// ---------------------------------------------------------------- zero procedure (hardware rigs)

async function zeroRig() {
  const text = `Put rig ${ui.rig}'s arm at its rest position and let both muscles settle at rest pressure. `
    + 'The encoder count there becomes θ = 0 and each sensor\'s offset is set so that it reads the rest pressure. '
    + 'The rig records the measurement.';
  if (!await askFirst('Zero the rig?', text, 'Zero now')) return;
  try {
    const { zero } = await api(`/rigs/${encodeURIComponent(ui.rig)}/zero`, { method: 'POST' });
    const line = `Zeroed: θ read ${fmt(zero.theta_before_deg, 3)}° at rest (now 0°, encoder count ${zero.zero_counts}); `
      + `P1 ${fmt(zero.p1_before_psi, 2)} → ${fmt(zero.rest_p1_psi, 2)} psi, P2 ${fmt(zero.p2_before_psi, 2)} → ${fmt(zero.rest_p2_psi, 2)} psi.`;
    $('#zero-result').textContent = line;
    $('#zero-result').hidden = false;
    toast('Zero recorded');
    watchControl();
  } catch (e) {
    toast(`Zero: ${e.message}`, { error: true });
  }
}

async function releaseControl() {
  try { await api(`/rigs/${encodeURIComponent(ui.rig)}/lease`, { method: 'DELETE' }); toast(`Released rig ${ui.rig}`); } catch (e) { toast(e.message, { error: true }); }
  watchControl();
}

async function takeOver() {
  const holder = control.lease ? control.lease.holder : 'nobody';
  if (!await askFirst('Take over the rig?', `${holder} controls rig ${ui.rig}. Taking over is recorded in the audit log.`, 'Take over')) return;
  try { await api(`/rigs/${encodeURIComponent(ui.rig)}/lease`, { method: 'POST', body: { take_over: true } }); toast(`You control rig ${ui.rig}`); } catch (e) { toast(e.message, { error: true }); }
  watchControl();
}

function start() {
  makePlots();
  $('#release-control').addEventListener('click', releaseControl);
  $('#zero-rig').addEventListener('click', zeroRig);
  const refreshQueue = mountQueue($('#queue-panel'), () => ui.rig);
  $('#queue-add').addEventListener('click', async () => {
    const experiment = readExperiment();
    if (!experiment) { $('#launch-error').textContent = 'Fix the marked fields first.'; return; }
    try {
      const { item_id: item, estimated_s: s } = await api(`/rigs/${encodeURIComponent(ui.rig)}/queue`, { method: 'POST', body: { experiment: { ...experiment, ...(experiment.controller ? checkTerms() : {}) } } });
      toast(`Queued as item ${item} (${fmt(s, 0)} s)`);
    } catch (e) { $('#launch-error').textContent = e.message; }
    refreshQueue();
  });
  $('#take-over').addEventListener('click', takeOver);
  // Leaving the page gives the rig back at once (else it lapses after the silence).
  window.addEventListener('pagehide', () => {
    if (holdsRig()) fetch(`/api/v1/rigs/${encodeURIComponent(ui.rig)}/lease`, { method: 'DELETE', keepalive: true });
  });
  $('#viewer-only').hidden = mayAct('operator');
  if (!mayAct('operator')) for (const id of ['#start', '#stop', '#apply-gains', '#clear-trip', '#queue-add']) $(id).disabled = true;
  $('#rig').addEventListener('change', (e) => selectRig(e.target.value));
  $('#controller-kind').addEventListener('change', showGainFields); // the form's input listener checks it
  $$('#controller-form input, #controller-form select').forEach((i) => i.addEventListener('input', gainsChanged));
  $('#valve-lag').addEventListener('input', experimentChanged);
  $('#use-identified').addEventListener('change', experimentChanged);
  $('#ref-kind').addEventListener('change', () => { buildReferenceFields(); experimentChanged(); });
  $('#duration').addEventListener('input', experimentChanged);
  $('#load-table-41').addEventListener('click', () => loadTable('4.1'));
  $('#load-table-42').addEventListener('click', () => loadTable('4.2'));
  $('#experiment-form').addEventListener('submit', launch);
  $('#controller-form').addEventListener('submit', applyGainsLive);
  $('#stop').addEventListener('click', () => command('stop'));
  $('#estop').addEventListener('click', estop);
  $('#clear-trip').addEventListener('click', () => command('clear-trip'));
  $('#window-s').addEventListener('change', setDecimation);
  document.addEventListener('keydown', keyboard);
  showGainFields();
  buildReferenceFields();
  const saved = localStorage.getItem('muscle-lab.rig');
  const options = $$('#rig option').map((o) => o.value);
  const name = options.includes(saved) ? saved : options[0];
  if (name) {
    $('#rig').value = name;
    selectRig(name).catch((e) => toast(`Rig ${name}: ${e.message}`, { error: true }));
  }
  setInterval(watchSilence, 250);
  startReplay();
  requestAnimationFrame(draw);
}

start();
