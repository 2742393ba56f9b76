// The rig's live socket (`/rigs/{rig}/live`): frames to the handlers, reconnection with back-off,
// and the link-lost state (every live value greyed out and marked stale, a banner saying so) when
// the socket closes or falls silent.

import { $, $$ } from './common.js';

/** Status frames come every second: this much silence means the link is gone even if no close came. */
const SILENCE_MS = 2500;

const link = { socket: null, reconnectMs: 500, lastFrameAt: 0, rig: null, handlers: {} };

/**
 * Opens rig `rig`'s live socket (closing the one before), calling `handlers.samples(frame)`,
 * `.status(rig)`, `.event(event)` and `.gap(dropped)`; reconnects by itself.
 */
export function connect(rig, handlers) {
  link.rig = rig;
  link.handlers = handlers;
  open();
}

function open() {
  if (link.socket) link.socket.close();
  const scheme = location.protocol === 'https:' ? 'wss' : 'ws';
  const socket = new WebSocket(`${scheme}://${location.host}/api/v1/rigs/${encodeURIComponent(link.rig)}/live?fps=60`);
  link.socket = socket;
  socket.onopen = () => { link.reconnectMs = 500; };
  socket.onmessage = (message) => {
    link.lastFrameAt = performance.now();
    setLinkLost(false);
    const frame = JSON.parse(message.data);
    const on = link.handlers;
    if (frame.type === 'samples') on.samples(frame);
    else if (frame.type === 'status') on.status(frame.rig);
    else if (frame.type === 'event') on.event(frame.event);
    else if (frame.type === 'gap') on.gap(frame.dropped_samples);
  };
  socket.onclose = () => {
    if (link.socket !== socket) return;
    setLinkLost(true);
    $('#st-connected').textContent = 'reconnecting…';
    $('#st-connected').className = 'warn';
    setTimeout(open, link.reconnectMs);
    link.reconnectMs = Math.min(link.reconnectMs * 2, 8000);
  };
}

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

/** Watches for a silent link (every 250 ms). */
export function watchSilence() {
  setInterval(() => {
    if (link.lastFrameAt && performance.now() - link.lastFrameAt > SILENCE_MS) setLinkLost(true);
  }, 250);
}
