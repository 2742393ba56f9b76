// Time-series plots on uPlot (the npm package, served at /vendor): a plot factory that follows its
// container's width, and the ring buffer the console's live plots scroll through.

import { fmt } from './common.js';

/** Colours for up to 12 overlaid runs, distinguishable in print and by most colour-blind readers. */
export const PALETTE = ['#0b5cad', '#c0392b', '#1f7a70', '#b35900', '#6a4c93', '#8c564b',
  '#1670a8', '#d62828', '#3f7775', '#8e5a65', '#3d405b', '#3d7a1f'];

/**
 * The signal plots the console and the run page share, by the id of their container
 * (`#plot-{name}`): axis label, height, the sample columns they draw and how.
 */
export const SIGNAL_PLOTS = {
  angle: { yLabel: 'angle (°)', height: 210, columns: ['theta_deg', 'theta_ref_deg', 'theta_pred_deg'],
    series: [{ label: 'θ', stroke: '#0b5cad', width: 2 }, { label: 'θ ref (dashed)', stroke: '#c0392b', dash: [6, 4] },
      { label: 'θ predicted', stroke: '#555555', dash: [2, 3] }] },
  error: { yLabel: 'error (°)', height: 130, columns: ['error_deg'], series: [{ label: 'θ error', stroke: '#6a4c93' }] },
  pressure: { yLabel: 'pressure (psi)', height: 170, columns: ['p1_cmd_psi', 'p1_psi', 'p2_cmd_psi', 'p2_psi'],
    // Every colour at least 3:1 against white; a command is dashed, and its label says so.
    series: [{ label: 'P1 cmd (dashed)', stroke: '#1f7a70', dash: [5, 3] }, { label: 'P1', stroke: '#1f7a70', width: 2 },
      { label: 'P2 cmd (dashed)', stroke: '#b35900', dash: [5, 3] }, { label: 'P2', stroke: '#b35900', width: 2 }] },
  control: { yLabel: 'control (psi)', height: 160, columns: ['u_p_psi', 'u_i_psi', 'u_ff_psi'],
    series: [{ label: 'P term', stroke: '#1982c4' }, { label: 'I term', stroke: '#8c564b' }, { label: 'feed-forward', stroke: '#3d7a1f' }] },
};

/** The column no sample carries: the pre-flight check's predicted θ, drawn from its trace. */
export const PREDICTED = 'theta_pred_deg';

/**
 * The predicted θ of a pre-flight trace ({t_s, theta_deg}, in time order) at each time of `ts`
 * (in time order), linearly interpolated; null outside the trace (uPlot draws nothing there).
 */
export function predictedAt(trace, ts) {
  const out = new Array(ts.length).fill(null);
  if (!trace || !trace.t_s || trace.t_s.length < 2) return out;
  const [tt, yy] = [trace.t_s, trace.theta_deg];
  let j = 0;
  for (let i = 0; i < ts.length; i += 1) {
    const t = ts[i];
    if (t < tt[0] || t > tt[tt.length - 1]) continue;
    while (j < tt.length - 2 && tt[j + 1] < t) j += 1;
    const span = tt[j + 1] - tt[j];
    out[i] = span > 0 ? yy[j] + ((t - tt[j]) / span) * (yy[j + 1] - yy[j]) : yy[j];
  }
  return out;
}

/** Makes the `names` of SIGNAL_PLOTS in their containers: [{plot, columns}], with `options` added. */
export function signalPlots(names, options = {}) {
  return names.map((name) => {
    const { columns, ...spec } = SIGNAL_PLOTS[name];
    return { plot: timePlot(document.getElementById(`plot-${name}`), { ...spec, ...options }), columns };
  });
}

/**
 * A uPlot time plot in `container`. `series`: [{label, stroke, dash, width}]. `yLabel` names the
 * axis with its unit. Options: `height`, `syncKey` (a shared cursor), `onZoom(min, max)` after a
 * drag-zoom, `live` (a scope: its x span and y envelope are the caller's, `plot.xSpan` and
 * `plot.yEnvelope`, and its legend reads the latest values while no cursor is over it),
 * `markers`. Returns the uPlot instance, which follows its container's width.
 */
export function timePlot(container, { series, yLabel, height = 190, syncKey, onZoom, live = false, markers }) {
  // Off the plot, a scope's legend reads each signal's newest value rather than "–".
  const readOut = (u, v, si, idx) => fmt(live && idx == null ? lastValue(u.data[si]) : v, 3);
  const opts = {
    width: Math.max(300, container.clientWidth),
    height,
    // The legend reads every signal out at the cursor, live plots too.
    legend: { live: true },
    cursor: { sync: syncKey ? { key: syncKey } : undefined, drag: { x: !live, y: false } },
    scales: {
      // A scope's span is the window it shows, whatever part of it has data yet.
      x: live ? { time: false, range: (u, min, max) => u.xSpan || [min, max] } : { time: false },
      // Automatic unless the scope tools fixed the limits (`plot.yLimits`) or a scope at rest
      // shows its envelope (`plot.yEnvelope`); never narrower than `plot.yMinSpan`.
      y: { range: (u, min, max) => scopeYRange(uPlot.rangeNum(min, max, 0.1, true), { limits: u.yLimits, envelope: u.yEnvelope, minSpan: u.yMinSpan }) },
    },
    axes: [
      // Plain seconds: uPlot's default groups thousands ("1,160.5").
      { label: 'time (s)', size: 36, values: (u, splits) => plainTicks(splits) },
      { label: yLabel, size: 56 },
    ],
    series: [{ label: 't (s)', value: readOut },
      ...series.map((s) => ({ label: s.label, stroke: s.stroke, dash: s.dash, width: s.width || 1.5,
        points: { show: false }, value: readOut }))],
    hooks: {},
  };
  if (markers) {
    // Vertical lines at the times `markers()` gives ({t_s, label}): gain changes, trips, stops.
    opts.hooks.draw = [(u) => {
      const { ctx, bbox } = u;
      ctx.save();
      ctx.strokeStyle = '#6a4c93';
      ctx.fillStyle = '#6a4c93';
      ctx.setLineDash([4, 3]);
      ctx.font = `${Math.round(11 * devicePixelRatio)}px sans-serif`;
      // Labels of marks close together (a trip and the end it caused) stack rather than overlap.
      let [lastX, row] = [-Infinity, 0];
      for (const { t_s: t, label } of markers()) {
        const x = Math.round(u.valToPos(t, 'x', true));
        if (x < bbox.left || x > bbox.left + bbox.width) continue;
        row = x - lastX < 80 * devicePixelRatio ? row + 1 : 0;
        lastX = x;
        ctx.beginPath();
        ctx.moveTo(x, bbox.top);
        ctx.lineTo(x, bbox.top + bbox.height);
        ctx.stroke();
        ctx.fillText(label, x + 3, bbox.top + (12 + 12 * row) * devicePixelRatio);
      }
      ctx.restore();
    }];
  }
  if (onZoom) {
    opts.hooks.setSelect = [(u) => {
      if (u.select.width > 2) {
        const min = u.posToVal(u.select.left, 'x');
        const max = u.posToVal(u.select.left + u.select.width, 'x');
        onZoom(min, max);
      }
    }];
  }
  // The plot follows its container (a resized window, a phone turned); a plot replaced by another
  // (compare) stops watching.
  const resized = new ResizeObserver(() => {
    const width = Math.max(300, container.clientWidth);
    if (Math.abs(width - plot.width) > 1) plot.setSize({ width, height });
  });
  opts.hooks.destroy = [() => resized.disconnect()];
  const data = [[], ...series.map(() => [])];
  const plot = new uPlot(opts, data, container);
  resized.observe(container);
  return plot;
}

/** The newest value of a plotted column that is a number (null: none yet). */
export function lastValue(column) {
  for (let i = (column ? column.length : 0) - 1; i >= 0; i -= 1) {
    if (typeof column[i] === 'number' && Number.isFinite(column[i])) return column[i];
  }
  return null;
}

/**
 * A scope's y range: the scope tools' fixed `limits`, else its `envelope` (at rest), else `auto`
 * ([min, max] from the data) widened about its middle to at least `minSpan`.
 */
export function scopeYRange(auto, { limits = null, envelope = null, minSpan = 0 } = {}) {
  if (limits) return limits;
  if (envelope) return envelope;
  const [lo, hi] = auto;
  if (!Number.isFinite(lo) || !Number.isFinite(hi) || !(minSpan > 0) || hi - lo >= minSpan) return auto;
  const middle = (lo + hi) / 2;
  return [middle - minSpan / 2, middle + minSpan / 2];
}

/**
 * A scope's x span for a window of `windowS` seconds: at rest the seconds before now (its times
 * are made relative to the newest reading), else run time, the window from the run's start
 * until the newest sample `newestS` passes it, then the window that ends there.
 */
export function scopeXSpan(state, newestS, windowS) {
  if (state === 'rest') return [-windowS, 0];
  return newestS > windowS ? [newestS - windowS, newestS] : [0, windowS];
}

/** Tick labels with as few decimals as the ticks need and no digit grouping. */
export function plainTicks(splits) {
  let decimals = 0;
  while (decimals < 6 && !splits.every((v) => v == null || Math.abs(v * 10 ** decimals - Math.round(v * 10 ** decimals)) < 1e-6)) decimals += 1;
  return splits.map((v) => (v == null ? '' : (Math.abs(v) < 0.5 * 10 ** -decimals ? 0 : v).toFixed(decimals)));
}

/**
 * How a run left the scope, in words, from its `tripped` or `experiment_ended` event: "tripped
 * (estop)", "ended (completed)".
 */
export function runOutcome(event) {
  const trip = event.trip || null;
  if (event.kind === 'tripped') return `tripped (${(trip && trip.reason) || event.reason || 'trip'})`;
  const reason = event.reason || 'ended';
  if (trip || ['estop', 'tripped', 'watchdog'].includes(reason)) return `tripped (${(trip && trip.reason) || reason})`;
  return `ended (${reason})`;
}

/**
 * What the scope shows, in words: `state` 'rest' (the rig's readings), 'run' (run `run` live) or
 * 'ended' (run `run`'s last window, frozen, `outcome` from `runOutcome`, else unknown yet).
 */
export function scopeCaption({ state, run, outcome, windowS, starting = false }) {
  if (state === 'rest') return `The rig at rest: its last ${windowS} s (time 0 is now)`;
  if (state === 'run') return `Run ${run}: live, time from its start`;
  const next = starting ? 'the next run is starting' : 'until the next run starts';
  return `Run ${run} — ${outcome || 'ended'}: its last ${windowS} s, frozen ${next}`;
}

/**
 * A fixed-capacity ring buffer of columns (t plus `columns` signals) for a scrolling window.
 * Appending allocates nothing; `view(windowS)` copies the last `windowS` seconds in time order.
 */
export class LiveWindow {
  constructor(columns, capacity) {
    this.capacity = capacity;
    this.t = new Float64Array(capacity);
    this.cols = Array.from({ length: columns }, () => new Float64Array(capacity));
    this.head = 0;
    this.length = 0;
  }

  clear() {
    this.head = 0;
    this.length = 0;
  }

  push(t, values) {
    this.t[this.head] = t;
    for (let c = 0; c < this.cols.length; c += 1) this.cols[c][this.head] = values[c];
    this.head = (this.head + 1) % this.capacity;
    this.length = Math.min(this.length + 1, this.capacity);
  }

  /** The points within `windowS` seconds of the newest: [t, ...columns] as plain arrays for uPlot. */
  view(windowS) {
    const n = this.length;
    if (!n) return [[], ...this.cols.map(() => [])];
    const newest = this.t[(this.head - 1 + this.capacity) % this.capacity];
    let count = 0;
    while (count < n && this.t[(this.head - 1 - count + 2 * this.capacity) % this.capacity] >= newest - windowS) count += 1;
    const start = (this.head - count + this.capacity) % this.capacity;
    const pick = (column) => {
      const out = new Array(count);
      for (let i = 0; i < count; i += 1) out[i] = column[(start + i) % this.capacity];
      return out;
    };
    return [pick(this.t), ...this.cols.map(pick)];
  }
}

/**
 * Every how many samples a live window keeps so that a window of `windowS` seconds at `rateHz`
 * draws at most `points` points (1: every sample).
 */
export function decimationFor(rateHz, windowS, points) {
  if (!(rateHz > 0) || !(windowS > 0) || !(points > 0)) return 1;
  return Math.max(1, Math.ceil((rateHz * windowS) / points));
}

/**
 * Thins a live frame (`{t_s, [column]: values}`) into `push(t, values)`: every `every`-th sample,
 * counting on from `skip` (samples since the last one kept, carried from frame to frame); a
 * column the frame lacks reads undefined. Returns `{skip, received}` (the new count, samples seen).
 */
export function thinFrame(frame, columns, every, skip, push) {
  const t = frame.t_s || [];
  const data = columns.map((c) => frame[c] || []);
  const values = new Array(columns.length);
  let count = skip;
  for (let i = 0; i < t.length; i += 1) {
    count += 1;
    if (count < every) continue;
    count = 0;
    for (let c = 0; c < columns.length; c += 1) values[c] = data[c][i];
    push(t[i], values);
  }
  return { skip: count, received: t.length };
}

/**
 * Scope tools under a plot: fixed or automatic y-limits, and exports of what it shows: the plot as
 * PNG and its visible span as CSV, named `{prefix}-{name}`.
 */
export function addScopeTools(container, plot, name, prefix) {
  const id = `${container.id}-tools`;
  const input = (what) => {
    const box = document.createElement('input');
    Object.assign(box, { type: 'text', inputMode: 'decimal', id: `${id}-${what}`, size: 6, placeholder: 'auto' });
    box.setAttribute('aria-label', `${name}: y ${what}`);
    return box;
  };
  const [low, high] = [input('min'), input('max')];
  const apply = () => {
    const [a, b] = [Number(low.value), Number(high.value)];
    const fixed = low.value.trim() !== '' && high.value.trim() !== '' && Number.isFinite(a) && Number.isFinite(b) && a < b;
    plot.yLimits = fixed ? [a, b] : null;
    container.dataset.ylimits = fixed ? `${a},${b}` : 'auto';
    plot.setData(plot.data);
  };
  low.addEventListener('change', apply);
  high.addEventListener('change', apply);
  const png = document.createElement('button');
  Object.assign(png, { type: 'button', className: 'secondary', textContent: 'PNG' });
  png.title = `Save the ${name} plot as an image`;
  png.addEventListener('click', () => download(plot.ctx.canvas.toDataURL('image/png'), `${prefix}-${name}.png`));
  const csv = document.createElement('button');
  Object.assign(csv, { type: 'button', className: 'secondary', textContent: 'CSV' });
  csv.title = `Save the visible span of the ${name} plot as CSV`;
  csv.addEventListener('click', () => {
    const { min, max } = plot.scales.x;
    const header = plot.series.map((s) => `"${s.label}"`).join(',');
    const rows = [];
    for (let i = 0; i < plot.data[0].length; i += 1) {
      const t = plot.data[0][i];
      if (t >= min && t <= max) rows.push(plot.data.map((column) => column[i] ?? '').join(','));
    }
    const text = `${header}\n${rows.join('\n')}\n`;
    download(`data:text/csv;charset=utf-8,${encodeURIComponent(text)}`, `${prefix}-${name}-${fmt(min, 3)}-${fmt(max, 3)}s.csv`);
  });
  const label = document.createElement('span');
  label.className = 'unit';
  label.textContent = 'y limits';
  const tools = document.createElement('div');
  Object.assign(tools, { id, className: 'scope-tools' });
  tools.append(label, low, '–', high, png, csv);
  container.after(tools);
}

function download(href, filename) {
  const a = document.createElement('a');
  Object.assign(a, { href, download: filename });
  document.body.append(a);
  a.click();
  a.remove();
}
