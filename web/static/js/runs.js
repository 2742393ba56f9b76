// The archive: a filterable (by the API), sortable (here) table of runs, with notes and tags
// edited in place, selection for comparison, and export links.

import { $, $$, api, el, toast, badge, splitList, gainLabel, settleBadge, ready, describeReference, headline, headlineText, compareHeadlines } from './common.js';
import { runFilters } from './contract.js';
import { labelOf } from './labels.js';

const PAGE = 200;
const state = { runs: [], total: 0, sortKey: 'id', ascending: false, selected: new Set() };

function sortValue(run, key) {
  if (key === 'source') return run.rig || run.mode;
  return run[key];
}

function query() {
  const params = new URLSearchParams();
  for (const input of $$('#filters input, #filters select')) {
    if (input.value) params.set(input.name, input.type === 'date' && input.name === 'to' ? `${input.value}T23:59:59Z` : input.value);
  }
  return params;
}

async function load({ append = false } = {}) {
  const params = query();
  params.set('limit', PAGE);
  params.set('offset', append ? state.runs.length : 0);
  history.replaceState(null, '', `?${query()}`);
  try {
    const body = await api(`/runs?${params}`);
    state.runs = append ? state.runs.concat(body.runs) : body.runs;
    state.total = body.total;
    render();
    offerRigs(state.runs);
  } catch (e) {
    toast(`Cannot list runs: ${e.message}`, { error: true });
  }
}

/** The launch gains a run was given (those left out are its table's), and how often they changed. */
function gainsText(run) {
  const controller = (run.spec || {}).controller;
  if (!controller) return '–';
  const given = Object.entries(controller).filter(([, v]) => typeof v === 'number')
    .map(([k, v]) => `${gainLabel(k)[0]} ${v}`);
  const table = controller.kind === 'pi' ? 'Table 4.1' : 'Table 4.2';
  const text = given.length ? given.join(', ') : table;
  return run.gain_changes ? `${text} · changed ${run.gain_changes}×` : text;
}

function tagsCell(run) {
  const input = el('input', { type: 'text', value: (run.tags || []).join(', '), 'aria-label': `Tags of run ${run.id}`, 'data-edit': 'tags' });
  input.addEventListener('change', () => save(run, { tags: splitList(input.value) }, input));
  return input;
}

function notesCell(run) {
  const input = el('input', { type: 'text', value: run.notes || '', 'aria-label': `Notes of run ${run.id}`, 'data-edit': 'notes' });
  input.addEventListener('change', () => save(run, { notes: input.value }, input));
  return input;
}

async function save(run, patch, input) {
  try {
    const updated = await api(`/runs/${run.id}`, { method: 'PATCH', body: patch });
    Object.assign(run, updated);
    input.setAttribute('aria-invalid', 'false');
    input.dataset.saved = 'true';
    toast(`Run ${run.id} saved`);
  } catch (e) {
    input.setAttribute('aria-invalid', 'true');
    toast(`Run ${run.id}: ${e.message}`, { error: true });
  }
}

function render() {
  const { sortKey, ascending } = state;
  const rows = [...state.runs].sort((a, b) => {
    // A headline sorts within its metric only: overshoot in % never interleaves with errors in °.
    if (sortKey === 'headline') return compareHeadlines(a, b, ascending);
    const x = sortValue(a, sortKey);
    const y = sortValue(b, sortKey);
    if (x === y) return 0;
    if (x === null || x === undefined) return 1;
    if (y === null || y === undefined) return -1;
    return (x < y ? -1 : 1) * (ascending ? 1 : -1);
  });
  for (const th of $$('#runs-table th[data-sort]')) {
    th.setAttribute('aria-sort', th.dataset.sort === sortKey ? (ascending ? 'ascending' : 'descending') : 'none');
  }
  const tbody = $('#runs-table tbody');
  tbody.replaceChildren(...rows.map((run) => {
    const check = el('input', { type: 'checkbox', 'aria-label': `Select run ${run.id}`, value: run.id, checked: state.selected.has(run.id) });
    check.addEventListener('change', () => {
      if (check.checked) state.selected.add(run.id); else state.selected.delete(run.id);
      updateCompare();
    });
    const label = headlineText(headline(run));
    return el('tr', { 'data-run': run.id },
      el('td', {}, check),
      el('td', { class: 'num' }, el('a', { href: `/runs/${run.id}` }, run.id)),
      el('td', {}, el('time', { datetime: run.created_at }, new Date(run.created_at).toLocaleString())),
      el('td', {}, run.rig ? `${run.rig} (${run.mode})` : run.mode, run.launched_by ? el('small', { class: 'by' }, ` by ${run.launched_by}`) : ''),
      el('td', {}, run.muscle),
      el('td', {}, run.controller_kind || 'open loop'),
      el('td', { class: 'gains-cell' }, gainsText(run)),
      el('td', { class: 'num' }, run.batch_id ? el('a', { href: `/batches?id=${run.batch_id}` }, `batch ${run.batch_id}`) : '–'),
      el('td', { class: 'what' }, describeReference(run.spec) || run.reference_kind),
      el('td', { class: 'status-cell' }, badge(run.status, run.metrics), ' ', settleBadge(run.metrics) || ''),
      el('td', { class: 'headline' }, label),
      el('td', {}, tagsCell(run)),
      el('td', {}, notesCell(run)),
      el('td', {}, el('a', { href: `/api/v1/runs/${run.id}/samples?format=csv`, download: `run-${run.id}.csv` }, 'CSV'), ' ',
        el('a', { href: `/api/v1/runs/${run.id}/mcap` }, 'MCAP')));
  }));
  if (!rows.length) {
    // An empty archive says how to fill it; an empty filter says so.
    const filtered = $$('#filters input, #filters select').some((i) => i.value !== '');
    const text = filtered ? 'No run matches these filters.'
      : 'No runs yet. Start one from the Console (a step on the simulated rig takes 3 s), or POST /api/v1/experiments.';
    tbody.replaceChildren(el('tr', {}, el('td', { colspan: 20, class: 'hint', id: 'runs-empty' }, text)));
  }
  $('#runs-count').textContent = `${state.runs.length} of ${state.total} runs`;
  $('#load-more').hidden = state.runs.length >= state.total;
  updateCompare();
}

function updateCompare() {
  const button = $('#compare-selected');
  const n = state.selected.size;
  button.disabled = n < 1 || n > 12;
  button.textContent = n ? `Compare ${n} selected` : 'Compare selected';
}

/**
 * Fills the filter selects from the API's contract (`runFilters`): every option is a value
 * `GET /runs` takes, so the page cannot offer one it refuses.
 */
function fillFilters(doc) {
  for (const [name, values] of Object.entries(runFilters(doc))) {
    const select = $(`#filters select[name=${name}]`);
    if (!select) continue;
    select.replaceChildren(el('option', { value: '' }, 'any'),
      ...values.map((v) => el('option', { value: v }, name === 'controller' ? labelOf(v) : v)));
  }
}

/**
 * Offers the rigs this server drives and those of the runs shown as the rig filter's choices: an
 * archive several servers share (or an archive-only server's) holds runs of rigs driven elsewhere.
 */
async function offerRigs(runs = []) {
  const names = new Set(runs.map((run) => run.rig).filter(Boolean));
  try {
    for (const rig of (await api('/rigs')).rigs) names.add(rig.name);
  } catch {
    // The runs' own rigs are offered all the same.
  }
  $('#rig-names').replaceChildren(...[...names].sort().map((name) => el('option', { value: name })));
}

async function start() {
  try {
    fillFilters(await ready());
  } catch (e) {
    toast(`Cannot read the API's contract: ${e.message}`, { error: true });
  }
  const params = new URLSearchParams(location.search);
  for (const input of $$('#filters input, #filters select')) {
    if (params.has(input.name)) input.value = input.name === 'to' ? params.get('to').slice(0, 10) : params.get(input.name);
  }
  $('#filters').addEventListener('submit', (e) => { e.preventDefault(); load(); });
  $('#filters').addEventListener('reset', () => setTimeout(load, 0));
  for (const th of $$('#runs-table th[data-sort]')) {
    th.querySelector('button').addEventListener('click', () => {
      const key = th.dataset.sort;
      state.ascending = state.sortKey === key ? !state.ascending : key !== 'id' && key !== 'created_at';
      state.sortKey = key;
      render();
    });
  }
  $('#compare-selected').addEventListener('click', () => {
    location.href = `/compare?runs=${[...state.selected].sort((a, b) => a - b).join(',')}`;
  });
  $('#load-more').addEventListener('click', () => load({ append: true }));
  load();
}

start();
