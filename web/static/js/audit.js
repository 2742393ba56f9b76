// The audit log (admins only): who did what, when, from where, and what came of it, newest first.

import { $, api, el } from './common.js';

async function load() {
  const params = new URLSearchParams();
  for (const input of $('#audit-filters').elements) if (input.name && input.value) params.set(input.name, input.value);
  params.set('limit', '500');
  const { entries } = await api(`/audit?${params}`);
  $('#audit-table tbody').replaceChildren(...entries.map((e) => el('tr', { class: e.outcome === 'ok' ? '' : 'warn' },
    el('td', {}, new Date(e.at).toLocaleString()),
    el('td', {}, `${e.actor || '(nobody)'}${e.role ? ` (${e.role})` : ''} · ${e.via}`),
    el('td', {}, e.remote || '–'),
    el('td', {}, e.action),
    el('td', {}, e.rig || ''),
    el('td', { class: 'asked' }, e.request ? JSON.stringify(e.request) : ''),
    el('td', {}, `${e.outcome} (${e.status})${e.message ? `: ${e.message}` : ''}`))));
}

$('#audit-filters').addEventListener('submit', (event) => { event.preventDefault(); load(); });
load();
