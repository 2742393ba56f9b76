// `/?replay=ID`: the plots play run ID back from the archive (labelled so, with its prediction and
// events), while the rig's status, Start and E-STOP stay live.

import { $, api, toast } from './common.js';
import { clearPlots, lastSampleT, mark, onSamples, setPredicted } from './console-plots.js';

const replay = { id: Number(new URLSearchParams(location.search).get('replay')) || null, socket: null, paused: false, duration: 0 };

/** Whether the page replays a run (its plots draw the archive, not the live samples). */
export function replaying() {
  return !!replay.id;
}

function send(message) {
  if (replay.socket && replay.socket.readyState === WebSocket.OPEN) replay.socket.send(JSON.stringify(message));
}

/** Starts the replay the URL asks for, if any. */
export async function startReplay() {
  if (!replay.id) return;
  $('#replay-banner').hidden = false;
  $('#replay-run').textContent = `run ${replay.id}`;
  $('#replay-run').href = `/runs/${replay.id}`;
  document.body.classList.add('replaying');
  // The run's prediction and its events (trips, gain changes) on the plots, as when it ran.
  try {
    const run = await api(`/runs/${replay.id}`);
    const check = (run.events || []).find((e) => e.kind === 'preflight' && e.body && e.body.trace);
    setPredicted(check ? check.body.trace : null);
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
      if (frame.state === 'looped' || frame.position_s < lastSampleT()) clearPlots();
    } else if (frame.type === 'error') toast(frame.detail, { error: true });
  };
  socket.onclose = () => { $('#replay-state').textContent = 'ended'; };
  $('#replay-toggle').addEventListener('click', () => send({ type: replay.paused ? 'play' : 'pause' }));
  $('#replay-speed').addEventListener('change', (e) => send({ type: 'speed', speed: Number(e.target.value) }));
  $('#replay-seek').addEventListener('change', (e) => { clearPlots(); send({ type: 'seek', t_s: Number(e.target.value) }); });
}
