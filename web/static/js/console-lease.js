// Who controls the rig: its lease as last seen, the console's heartbeat that renews it while this
// user holds it, releasing and taking over; and a hardware rig's zero procedure.

import { $, api, fmt, toast, me, mayAct } from './common.js';
import { askFirst } from './console-dialogs.js';
import { rig, rigPath } from './console-rig.js';

/** The rig's lease as last seen ({holder, ...} or null), the server's silence timeout, and whether
 * the last look failed (then the read-out says it is not current). */
const control = { lease: null, timeoutS: 30, timer: null, stale: false };

/** How often the console looks at the lease, seconds, at most: another's take shows within it. */
const LOOK_EVERY_S = 3;

/** Whether the signed-in user holds the rig. */
export function holdsRig() { return !!control.lease && control.lease.holder === (me() || {}).name; }

function showControl() {
  const lease = control.lease;
  const mine = holdsRig();
  const said = !lease ? 'free: your first action takes it' : mine ? 'you' : `${lease.holder} (since ${new Date(lease.since).toLocaleTimeString()})`;
  $('#st-control').textContent = control.stale ? `unknown (server not answering; last seen: ${said})` : said;
  $('#st-control').classList.toggle('stale', control.stale);
  $('#held').hidden = !lease || mine;
  if (lease && !mine) $('#held-by').textContent = lease.holder;
  $('#release-control').hidden = !mine;
  $('#take-over').hidden = !lease || mine || !mayAct('admin');
  const others = !!lease && !mine;
  for (const id of ['#start', '#stop', '#clear-trip']) $(id).classList.toggle('held', others);
}

/** The console's heartbeat: while this user holds the rig it renews the lease; it shows who does. */
export async function watchControl() {
  clearTimeout(control.timer);
  if (!rig.name) return;
  try {
    const state = await api(rigPath('/lease'));
    control.timeoutS = state.timeout_s;
    control.lease = state.lease;
    if (holdsRig() && mayAct('operator')) control.lease = await api(rigPath('/lease'), { method: 'POST' });
    control.stale = false;
  } catch (e) {
    control.stale = e.status !== 409;
    if (e.status === 409) control.lease = { holder: e.problem.holder, since: new Date().toISOString() };
  }
  showControl();
  control.timer = setTimeout(watchControl, Math.min(LOOK_EVERY_S, Math.max(0.5, control.timeoutS / 3)) * 1000);
}

/** Gives the rig back. */
export async function releaseControl() {
  try { await api(rigPath('/lease'), { method: 'DELETE' }); toast(`Released rig ${rig.name}`); } catch (e) { toast(e.message, { error: true }); }
  watchControl();
}

/** An admin takes the rig from its holder (asked first; audited). */
export async function takeOver() {
  const holder = control.lease ? control.lease.holder : 'nobody';
  if (!await askFirst('Take over the rig?', `${holder} controls rig ${rig.name}. Taking over is recorded in the audit log.`, 'Take over')) return;
  try { await api(rigPath('/lease'), { method: 'POST', body: { take_over: true } }); toast(`You control rig ${rig.name}`); } catch (e) { toast(e.message, { error: true }); }
  watchControl();
}

/** Leaving the page gives the rig back at once (else it lapses after the silence). */
export function releaseOnLeave() {
  window.addEventListener('pagehide', () => {
    if (holdsRig()) fetch(`/api/v1${rigPath('/lease')}`, { method: 'DELETE', keepalive: true });
  });
}

/** A hardware rig's zero procedure: the encoder's rest position and the sensors' offsets. */
export async function zeroRig() {
  const text = `Put rig ${rig.name}'s arm at its rest position and let both muscles settle at rest pressure. `
    + 'The encoder count there becomes θ = 0 and each sensor\'s offset is set so that it reads the rest pressure. '
    + 'The rig records the measurement.';
  if (!await askFirst('Zero the rig?', text, 'Zero now')) return;
  try {
    const { zero } = await api(rigPath('/zero'), { method: 'POST' });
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
