// The console's live plots, a scope: the ring buffer the live (or replayed) frames fill, thinned
// so a window draws at most PLOTTED_POINTS points, the launch's predicted θ, marks (gain changes,
// trips, the end), and the redraw loop with its frame-rate figures (`window.mlLive`). It shows the
// rig at rest (the seconds before now, over the rig's envelope), a run live (run time), or the
// last run's last window frozen and labelled once it ended or tripped, until the next run starts.

import { $ } from './common.js';
import { rig, maxAngleDeg } from './console-rig.js';
import { signalPlots, SIGNAL_PLOTS, LiveWindow, PREDICTED, predictedAt, addScopeTools, decimationFor, thinFrame,
  scopeXSpan, scopeCaption, runOutcome } from './plots.js';

const PLOTTED_POINTS = 2000;
const LIVE_PLOTS = ['angle', 'error', 'pressure'];
/** The live window's columns: every live plot's, in order. */
const COLUMNS = LIVE_PLOTS.flatMap((name) => SIGNAL_PLOTS[name].columns);

/** Live plot figures the page exposes (the E2E tests and the closing note read them). */
const live = window.mlLive = { frames: 0, samplesReceived: 0, pointsPlotted: 0, redraws: 0, fps: 0, gaps: 0, predictedPoints: 0 };
/** The live plots' uPlot instances by name (the E2E tests read their scales and data). */
const scope = window.mlScope = { plots: {} };

/** The smallest y span a run's autoscale shows, by plot (a held pressure is not a 0.04 psi band). */
const MIN_SPAN = { angle: 1, error: 0.5, pressure: 2 };

const view = {
  window: new LiveWindow(COLUMNS.length, 40000),
  plots: null,
  dirty: false,
  /** The newest sample's run time. */
  lastT: -Infinity,
  decimation: 1,
  skip: 0,
  /** Marks on the live plots, in run time: gain changes, trips, the end ({t_s, label}). */
  markers: [],
  /** The predicted θ trace drawn dashed ({t_s, theta_deg}), or null. */
  predicted: null,
  /** A launch's predicted θ, kept for its run's first samples while the scope shows another. */
  nextPredicted: undefined,
  /** 'rest' (the rig's readings), 'run' (`run`'s samples, live), 'ended' (`run`'s, frozen). */
  state: 'rest',
  /** The archive's id of the run on the scope (null at rest). */
  run: null,
  /** How that run ended, in words (`runOutcome`), once known. */
  outcome: null,
  /** A run was launched while the scope shows the last one frozen. */
  starting: false,
  fpsWindowStart: performance.now(),
  fpsRedraws: 0,
};

/** Makes the live plots in their containers, with their scope tools. */
export function makePlots() {
  view.plots = signalPlots(LIVE_PLOTS, { live: true, markers: shownMarkers });
  LIVE_PLOTS.forEach((name, i) => {
    Object.assign(view.plots[i].plot, { yMinSpan: MIN_SPAN[name], xSpan: scopeXSpan('rest', 0, windowSeconds()) });
    scope.plots[name] = view.plots[i].plot;
    addScopeTools(document.getElementById(`plot-${name}`), view.plots[i].plot, name, 'live');
  });
  showState();
}

/** The marks at the plotted times: at rest those are relative to the newest reading. */
function shownMarkers() {
  if (view.state !== 'rest') return view.markers;
  return view.markers.map((m) => ({ ...m, t_s: m.t_s - view.lastT }));
}

/** Says what the scope shows (`#scope-state`, its `data-state` and `data-run`). */
function showState() {
  const caption = $('#scope-state');
  if (!caption) return;
  caption.textContent = scopeCaption({ state: view.state, run: view.run, outcome: view.outcome, starting: view.starting, windowS: windowSeconds() });
  caption.dataset.state = view.state;
  caption.dataset.run = view.run === null ? '' : String(view.run);
}

/** Marks the plots at run time `t` (else the newest sample's). */
export function mark(label, t) {
  view.markers.push({ t_s: Number.isFinite(t) ? t : view.lastT, label });
  live.markers = view.markers.length;
  view.dirty = true;
}

/**
 * A launch: the scope keeps the last run frozen (or the rig at rest) until the launched run's
 * first samples replace it (`startRun`), saying meanwhile that the next run is starting.
 */
export function clearWindow() {
  view.starting = view.state === 'ended';
  showState();
}

/** Empties the window and forgets the clock (a replay's seek or loop). */
export function clearPlots() {
  view.window.clear();
  view.lastT = -Infinity;
}

/** The newest sample's run time. */
export function lastSampleT() {
  return view.lastT;
}

/**
 * Draws `trace` (a pre-flight trace, or null) as the predicted θ of the run that is starting: at
 * once if its samples are on the scope already, else from its first samples (a frozen run keeps
 * its own).
 */
export function setPredicted(trace) {
  if (view.state === 'run') view.predicted = trace;
  else view.nextPredicted = trace;
  view.dirty = true;
}

/**
 * The run on the scope ended (its `experiment_ended` event) or tripped (`tripped`): its last
 * window stays, frozen, labelled with how it ended. An event of another run (or of none: a trip at
 * rest, the live rig's beside a replay) changes nothing.
 */
export function runOver(event) {
  if (view.run === null || event.run_id !== view.run) return;
  freeze(runOutcome(event));
}

function freeze(outcome) {
  if (view.state === 'run') {
    view.state = 'ended';
    view.outcome = outcome;
  } else if (view.state === 'ended' && !view.outcome) {
    view.outcome = outcome; // a reading of the rig at rest came first, and could not say how
  } else return;
  view.dirty = true;
  showState();
}

/** Run `run`'s first samples (or its clock restarting, a replay's loop): the scope is its, live. */
function startRun(run) {
  view.window.clear();
  if (view.lastT > -Infinity) view.markers = []; // a replay marks its run before its first samples
  live.markers = view.markers.length;
  if (view.run !== run) {
    // Its launch's prediction, if this console launched it (else none: not the last run's).
    view.predicted = view.nextPredicted === undefined ? null : view.nextPredicted;
    view.nextPredicted = undefined;
  }
  Object.assign(view, { state: 'run', run, outcome: null, starting: false, skip: 0 });
  showState();
}

/** Counts a `gap` frame's dropped samples. */
export function countGap(dropped) {
  live.gaps += dropped;
}

function windowSeconds() { return Number($('#window-s').value); }

/** Thins a run's ticks so the window shows at most PLOTTED_POINTS points at `rateHz`. */
export function setDecimation(rateHz) {
  view.decimation = decimationFor(rateHz, windowSeconds(), PLOTTED_POINTS);
  view.dirty = true; // a frozen scope shows the new window too
  showState();
}

/** Adds a `samples` frame to the window. */
export function onSamples(frame) {
  live.frames += 1;
  const t = frame.t_s;
  if (!t || !t.length) return;
  const run = frame.run_id === undefined ? null : frame.run_id;
  live.samplesReceived += t.length;
  if (run === null) {
    // The rig at rest: a run on the scope is over (its event says how); a frozen one stays.
    if (view.state === 'run') freeze(null);
    if (view.state !== 'rest') return;
  } else if (run !== view.run || t[0] < view.lastT) startRun(run); // a new run, or its clock restarting
  // The rig at rest comes 20 times a second: every reading is drawn; a run's ticks are thinned.
  const every = run === null ? 1 : view.decimation;
  view.skip = thinFrame(frame, COLUMNS, every, view.skip, (ti, values) => view.window.push(ti, values)).skip;
  view.lastT = t[t.length - 1];
  view.dirty = true;
}

/** The y envelope of plot `name` at rest: θ and its error over the rig's angle envelope, the
 * pressures from 0 to the rig's pressure limit (null until the rig's description is known). */
function envelopeOf(name) {
  if (!rig.description) return null;
  if (name === 'pressure') return [0, rig.description.max_pressure_psi];
  return [-maxAngleDeg(), maxAngleDeg()];
}

/** The redraw loop (requestAnimationFrame). */
export function draw(now) {
  if (view.dirty && view.plots && !$('#pause-plots').checked) {
    view.dirty = false;
    const windowS = windowSeconds();
    const [times, ...columns] = view.window.view(windowS);
    const rest = view.state === 'rest';
    // At rest, the seconds before now (the core's clock counts from its start, not a run's).
    const newest = times.length ? times[times.length - 1] : 0;
    const ts = rest ? times.map((t) => t - newest) : times;
    // The launch's predicted θ, dashed, from the first frame (the frames carry no such column).
    const predicted = rest ? ts.map(() => null) : predictedAt(view.predicted, ts);
    columns[COLUMNS.indexOf(PREDICTED)] = predicted;
    live.predictedPoints = predicted.reduce((n, v) => n + (v === null ? 0 : 1), 0);
    const xSpan = scopeXSpan(view.state, newest, windowS);
    let next = 0;
    LIVE_PLOTS.forEach((name, i) => {
      const { plot, columns: names } = view.plots[i];
      plot.xSpan = xSpan;
      plot.yEnvelope = rest ? envelopeOf(name) : null;
      plot.setData([ts, ...columns.slice(next, next + names.length)]);
      next += names.length;
    });
    live.redraws += 1;
    live.pointsPlotted = ts.length;
    view.fpsRedraws += 1;
  }
  if (now - view.fpsWindowStart >= 1000) {
    live.fps = Math.round((view.fpsRedraws * 1000) / (now - view.fpsWindowStart));
    view.fpsRedraws = 0;
    view.fpsWindowStart = now;
    $('#plot-stats').textContent = `${live.fps} frames/s · ${live.pointsPlotted} points shown · ${live.samplesReceived} samples received`;
  }
  requestAnimationFrame(draw);
}
