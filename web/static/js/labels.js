// What the API's contract cannot say, for people: a label (and a unit, where the name carries none)
// for names the OpenAPI document gives, a form's starting values, and which reference kinds run
// open loop. Keyed by the API's names; a name missing here still shows, as itself with the unit
// its suffix says (`contract.unitFromName`), so a kind or field new in rt-core needs no web change.

import { unitFromName } from './contract.js';

/**
 * By name: `label`, `unit` (overrides the suffix's), `value` (a form's default). A reference
 * kind's entry may add `duration` (s), `openLoop` and `fields` (per-field overrides for that kind).
 */
export const LABELS = {
  // reference kinds
  step: { label: 'Step', duration: 3 },
  sine: { label: 'Sine', duration: 6 },
  ramp: { label: 'Ramp', duration: 3, fields: { amplitude_deg: { label: 'Final angle' } } },
  square: { label: 'Square', duration: 6 },
  chirp: { label: 'Chirp', duration: 10, fields: { amplitude_deg: { value: 3 }, sweep_s: { unit: 's, blank = duration' } } },
  free_vibration: { label: 'Free vibration', duration: 3, openLoop: true, fields: { initial_deg: { value: 10 } } },
  static: { label: 'Static staircase', duration: 7, openLoop: true },
  // reference fields
  amplitude_deg: { label: 'Amplitude', value: 5 },
  delay_s: { label: 'Delay', value: 0 },
  period_s: { label: 'Period', value: 2 },
  offset_deg: { label: 'Offset', value: 0 },
  slope_deg_per_s: { label: 'Slope', value: 10 },
  f0_hz: { label: 'Start frequency', value: 0.2 },
  f1_hz: { label: 'End frequency', value: 2 },
  sweep_s: { label: 'Sweep time', value: '' },
  initial_deg: { label: 'Release angle', value: 10 },
  dp_psi: { label: 'ΔP steps', unit: 'psi, comma-separated', value: '-4, -2, 2, 4' },
  hold_s: { label: 'Hold per step', value: 1.5 },
  // control laws and gains (the report's psi units)
  pi: { label: 'PI', table: '4.1' },
  pi_ff: { label: 'PI + FF', table: '4.2' },
  none: { label: 'none (open loop)' },
  kp: { label: 'Kp', unit: 'psi/rad' },
  ki: { label: 'Ki', unit: 'psi/(rad·s)' },
  kfp: { label: 'Kfp', unit: 'psi/rad' },
  kfv: { label: 'Kfv', unit: 'psi·s/rad' },
  lpf_tau_s: { label: 'Filter τ', unit: 's' },
  error_against: { label: 'Error against', value: 'filtered' },
  filtered: { label: 'filtered reference' },
  raw: { label: 'raw reference' },
  // why a verdict is what it is (`Reason`)
  unstable_linear: { label: 'the linearized loop is unstable' },
  sustained_oscillation: { label: 'the dry run keeps oscillating' },
  diverges: { label: 'the dry run diverges' },
  trips_envelope: { label: 'the dry run trips the safety envelope' },
  saturated: { label: 'the valves saturate much of the time' },
  slow: { label: 'it does not settle within the duration' },
  small_gain_margin: { label: 'the gain margin is small' },
  small_phase_margin: { label: 'the phase margin is small' },
  high_sensitivity: { label: 'the sensitivity peak Ms is above 2' },
};

/** A name's label: the table's, else the name itself. */
export function labelOf(name, table = LABELS) {
  const entry = table[name];
  return entry && entry.label ? entry.label : name;
}

/** A name's unit: the table's, else the one its suffix says ('' when none). */
export function unitOf(name, table = LABELS) {
  const entry = table[name];
  return entry && entry.unit !== undefined ? entry.unit : unitFromName(name);
}

/**
 * Names in the order people read them: those this table knows in its order (Kp before Ki, as the
 * report writes them), then the others in the order given (the document sorts its properties).
 */
export function inReadingOrder(names, table = LABELS) {
  const keys = Object.keys(table);
  const rank = (n) => (n in table ? keys.indexOf(n) : keys.length);
  return names.map((n, i) => [rank(n), i, n]).sort((a, b) => a[0] - b[0] || a[1] - b[1]).map(([, , n]) => n);
}
