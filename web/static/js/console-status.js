// The rig bar's status: link, muscle, loop timing, trip, the hardware safety lines, θ, pressures
// and the running run, from the live socket's status frames and events.

import { $, el, fmt, mayAct } from './common.js';
import { rig as selected, rateHz } from './console-rig.js';
import { follow, runEnded } from './console-run.js';

/** Whether the rig is tripped (Start waits for Clear trip), and its E-STOP chain is open. */
const safety = { tripped: false, chainOpen: false };

/** Whether the rig is tripped. */
export function isTripped() {
  return safety.tripped;
}

/** Shows a status frame's rig (`GET /rigs/{rig}`'s shape; a key left out is left as shown). */
export function showStatus(rig) {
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
    const rate = selected.description ? `${fmt(selected.description.rate_hz, 0)} Hz` : '';
    const periodUs = 1e6 / rateHz();
    const jitter = rig.loop.period_p99_us - periodUs;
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
    // A trip ends the run at the core, whatever the server's view has caught up with.
    const now = state && state.trip ? null : rig.running_run;
    if (!now) runEnded();
    else follow(now);
    $('#st-run').replaceChildren(now ? el('a', { href: `/runs/${now}` }, `run ${now} running`) : 'none');
  }
}

/**
 * The rig's latest reading from a sample frame (every frame, not the once-a-second status), so θ
 * and the pressures follow the core and never sit beside a trip with an old value.
 */
export function showLatest(frame) {
  const last = (name) => { const column = frame[name]; return column && column.length ? column[column.length - 1] : undefined; };
  const theta = last('theta_deg');
  if (theta !== undefined) $('#st-theta').textContent = `${fmt(theta, 2)}°`;
  const [p1, p2] = [last('p1_psi'), last('p2_psi')];
  if (p1 !== undefined && p2 !== undefined) $('#st-pressures').textContent = `${fmt(p1, 1)} / ${fmt(p2, 1)} psi`;
}

/** Run `id` (null: the followed one) has ended (its event, or a trip, which ends it): the bar says so at once. */
export function showRunEnded(id = null) {
  $('#st-run').replaceChildren('none');
  runEnded(id);
}

/** Shows the rig tripped (`trip`: {reason, limit, value}) or armed (null). */
export function setTrip(trip) {
  const dd = $('#st-trip');
  dd.textContent = trip ? `TRIPPED: ${tripText(trip)}` : 'armed';
  dd.className = trip ? 'bad' : 'ok';
  document.body.classList.toggle('tripped', !!trip);
  $('#clear-trip').hidden = !trip;
  // A tripped rig refuses starts: say so first, rather than asking about gains.
  safety.tripped = !!trip;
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
export function setSafetyLines(lines) {
  if ('estop_input' in lines) {
    const chain = lines.estop_input;
    const open = chain === 'open';
    $('#st-estop-chip').hidden = !chain;
    $('#st-estop').textContent = open ? 'OPEN' : 'closed';
    $('#st-estop').className = open ? 'bad' : 'ok';
    $('#estop-open').hidden = !open;
    document.body.classList.toggle('estop-open', open);
    if (open !== !!safety.chainOpen) {
      safety.chainOpen = open;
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

/** A trip in words: its reason, and the limit it crossed. */
export function tripText(trip) {
  const reason = typeof trip.reason === 'string' ? trip.reason : JSON.stringify(trip.reason);
  return trip.limit ? `${reason} (${fmt(trip.value, 2)} > ${fmt(trip.limit, 2)})` : reason;
}
