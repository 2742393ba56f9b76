// The console's selected rig: its name, description (`GET /rigs/{rig}`'s `rig`), muscle preset and
// identified parameters. Set by `console.js` when a rig is chosen; read by the other modules.

/** The selected rig. */
export const rig = {
  name: null,
  /** `GET /rigs/{rig}`'s description: rate, envelope, backend (null until loaded). */
  description: null,
  /** The rig's muscle preset (Tables 3.1-4.2). */
  preset: null,
  /** Parameters saved from /identify, else its rig file's (null: none). */
  identified: null,
};

/** The rig's loop rate (1000 Hz until its description is known). */
export function rateHz() {
  return rig.description ? rig.description.rate_hz : 1000;
}

/** The rig's angle envelope, ± degrees (20 until its description is known). */
export function maxAngleDeg() {
  return rig.description ? rig.description.max_angle_deg : 20;
}

/** `/api/v1/rigs/{rig}{path}`'s path for `api()`. */
export function rigPath(path = '') {
  return `/rigs/${encodeURIComponent(rig.name)}${path}`;
}
