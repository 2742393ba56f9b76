// A rig's experiment queue, as the console's panel and the /queue page show it: state and why it
// paused, the items still to run (progress, ETA, move up, remove), pause, resume and abort, and the
// finished items with their runs. Refreshed every 2 s from GET /api/v1/rigs/{rig}/queue.

import { $, api, describeExperiment, el, fmt, mayAct, toast } from './common.js';

function eta(seconds) {
  if (!seconds) return '–';
  const m = Math.floor(seconds / 60);
  return m ? `${m} min ${Math.round(seconds % 60)} s` : `${fmt(seconds, 0)} s`;
}

/** Shows rig `rig()`'s queue in `root` (a `.queue-panel`), refreshing it; returns `refresh`. */
export function mountQueue(root, rig) {
  const act = async (path, options, done) => {
    try { await api(`/rigs/${encodeURIComponent(rig())}/queue${path}`, options); if (done) toast(done); } catch (e) { toast(e.message, { error: true }); }
    refresh();
  };
  const operator = mayAct('operator');
  $('.queue-pause', root).addEventListener('click', () => act('/pause', { method: 'POST' }, 'Queue pauses after the current run'));
  $('.queue-resume', root).addEventListener('click', () => act('/resume', { method: 'POST' }, 'Queue resumed'));
  $('.queue-abort', root).addEventListener('click', () => act('/abort', { method: 'POST' }, 'Queue aborted: the current run stopped'));
  for (const button of root.querySelectorAll('button')) button.disabled = !operator;

  async function refresh() {
    if (!rig()) return;
    let queue;
    try { queue = await api(`/rigs/${encodeURIComponent(rig())}/queue`); } catch { return; }
    const state = $('.queue-state', root);
    state.textContent = queue.state === 'paused' ? `paused: ${queue.paused_reason || ''}` : queue.state;
    state.className = `queue-state ${queue.state === 'paused' ? 'warn' : ''}`;
    $('.queue-eta', root).textContent = queue.estimated_s ? `ETA ${eta(queue.estimated_s)}` : '';
    const rows = queue.items.map((item) => {
      const pending = item.position !== null;
      const runs = item.run_ids.map((id) => el('a', { href: `/runs/${id}` }, `${id}`));
      const links = runs.flatMap((a, i) => (i ? [', ', a] : [a]));
      return el('tr', { 'data-item': item.item_id, class: item.status },
        el('td', {}, pending ? item.position : '–'),
        el('td', {}, `${item.tag || `item ${item.item_id}`}`, el('br'), el('small', { class: 'what' }, describeExperiment(item.experiment))),
        el('td', {}, `${item.launched} / ${item.experiments}`),
        el('td', {}, item.status + (item.detail ? `: ${item.detail}` : '')),
        el('td', {}, pending ? eta(item.estimated_s) : ''),
        el('td', {}, ...links),
        el('td', {},
          pending && item.status === 'queued' && item.position > 1 && operator
            ? el('button', { type: 'button', class: 'secondary', title: 'Run earlier', onclick: () => act(`/${item.item_id}`, { method: 'PATCH', body: { position: item.position - 1 } }) }, '↑') : '',
          pending && item.status === 'queued' && operator
            ? el('button', { type: 'button', class: 'secondary', onclick: () => act(`/${item.item_id}`, { method: 'DELETE' }, `Item ${item.item_id} removed`) }, 'Remove') : ''));
    });
    $('.queue-items tbody', root).replaceChildren(...rows);
    root.dataset.state = queue.state;
  }

  refresh();
  setInterval(refresh, 2000);
  return refresh;
}
