// The console's live plots: the ring buffer the live (or replayed) frames fill, thinned so a
// window draws at most PLOTTED_POINTS points, the launch's predicted θ, marks (gain changes,
// trips, the end), and the redraw loop with its frame-rate figures (`window.mlLive`).

import { $ } from './common.js';
import { signalPlots, SIGNAL_PLOTS, LiveWindow, PREDICTED, predictedAt, addScopeTools, decimationFor, thinFrame } from './plots.js';

const PLOTTED_POINTS = 2000;
const LIVE_PLOTS = ['angle', 'error', 'pressure'];
/** The live window's columns: every live plot's, in order. */
const COLUMNS = LIVE_PLOTS.flatMap((name) => SIGNAL_PLOTS[name].columns);

/** Live plot figures the page exposes (the E2E tests and the closing note read them). */
const live = window.mlLive = { frames: 0, samplesReceived: 0, pointsPlotted: 0, redraws: 0, fps: 0, gaps: 0, predictedPoints: 0 };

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
  fpsWindowStart: performance.now(),
  fpsRedraws: 0,
};

/** Makes the live plots in their containers, with their scope tools. */
export function makePlots() {
  view.plots = signalPlots(LIVE_PLOTS, { live: true, markers: () => view.markers });
  LIVE_PLOTS.forEach((name, i) => addScopeTools(document.getElementById(`plot-${name}`), view.plots[i].plot, name, 'live'));
}

/** Marks the plots at run time `t` (else the newest sample's). */
export function mark(label, t) {
  view.markers.push({ t_s: Number.isFinite(t) ? t : view.lastT, label });
  live.markers = view.markers.length;
  view.dirty = true;
}

/** Empties the window (a launch), keeping the clock: a run restarting it also drops the marks. */
export function clearWindow() {
  view.window.clear();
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

/** Draws `trace` (a pre-flight trace, or null) as the predicted θ. */
export function setPredicted(trace) {
  view.predicted = trace;
}

/** Counts a `gap` frame's dropped samples. */
export function countGap(dropped) {
  live.gaps += dropped;
}

function windowSeconds() { return Number($('#window-s').value); }

/** Thins a run's ticks so the window shows at most PLOTTED_POINTS points at `rateHz`. */
export function setDecimation(rateHz) {
  view.decimation = decimationFor(rateHz, windowSeconds(), PLOTTED_POINTS);
}

/** Adds a `samples` frame to the window. */
export function onSamples(frame) {
  live.frames += 1;
  const t = frame.t_s;
  if (!t || !t.length) return;
  if (t[0] < view.lastT) { view.window.clear(); view.markers = []; } // a new run restarts its clock
  // The rig at rest comes 20 times a second: every reading is drawn; a run's ticks are thinned.
  const every = frame.run_id === null || frame.run_id === undefined ? 1 : view.decimation;
  const { skip, received } = thinFrame(frame, COLUMNS, every, view.skip, (ti, values) => view.window.push(ti, values));
  view.skip = skip;
  live.samplesReceived += received;
  view.lastT = t[t.length - 1];
  view.dirty = true;
}

/** The redraw loop (requestAnimationFrame). */
export function draw(now) {
  if (view.dirty && view.plots && !$('#pause-plots').checked) {
    view.dirty = false;
    const [ts, ...columns] = view.window.view(windowSeconds());
    // The launch's predicted θ, dashed, from the first frame (the frames carry no such column).
    const predicted = predictedAt(view.predicted, ts);
    columns[COLUMNS.indexOf(PREDICTED)] = predicted;
    live.predictedPoints = predicted.reduce((n, v) => n + (v === null ? 0 : 1), 0);
    let next = 0;
    for (const { plot, columns: names } of view.plots) {
      plot.setData([ts, ...columns.slice(next, next + names.length)]);
      next += names.length;
    }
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
