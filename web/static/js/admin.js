// Users and API tokens (admins only): list, add, change role, disable, set a password; create and
// revoke tokens. Every change goes through the REST API, which writes the audit log.

import { $, api, el, toast, ready } from './common.js';
import { enumValues } from './contract.js';

/** The roles, from the API's contract (`Role`), least first; filled before anything is shown. */
let ROLES = [];
/** The role a new user or token starts with when the form is reset. */
const DEFAULT_ROLE = 'operator';

function roleSelect(current, onChange) {
  const select = el('select', { 'aria-label': 'Role', onchange: (e) => onChange(e.target.value) },
    ...ROLES.map((r) => el('option', { value: r, selected: r === current }, r)));
  return select;
}

async function change(name, body, what) {
  try {
    await api(`/users/${encodeURIComponent(name)}`, { method: 'PATCH', body });
    toast(`${name}: ${what}`);
  } catch (e) {
    toast(`${name}: ${e.message}`, { error: true });
  }
  await loadUsers();
}

async function loadUsers() {
  const { users } = await api('/users');
  $('#users-table tbody').replaceChildren(...users.map((u) => el('tr', { 'data-user': u.name },
    el('td', {}, u.name),
    el('td', {}, roleSelect(u.role, (role) => change(u.name, { role }, `now ${role}`))),
    el('td', {}, u.has_password ? 'set' : 'none (one-time link only)'),
    el('td', {}, u.disabled ? 'disabled' : 'active'),
    el('td', {},
      el('button', { type: 'button', class: 'secondary', onclick: () => change(u.name, { disabled: !u.disabled }, u.disabled ? 'enabled' : 'disabled') },
        u.disabled ? 'Enable' : 'Disable'),
      el('button', { type: 'button', class: 'secondary', onclick: () => askPassword(u.name) }, 'Set password')))));
}

/**
 * Asks for `name`'s new password in the page's dialog (a masked, labelled field, typed twice), not
 * the browser's unmasked prompt; resolves once it is set or the dialog is cancelled.
 */
function askPassword(name) {
  const dialog = $('#password-dialog');
  const form = $('#password-form');
  form.reset();
  $('#password-user').textContent = name;
  $('#password-error').textContent = '';
  dialog.dataset.user = name;
  dialog.showModal();
  $('#pw-new').focus();
}

$('#password-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  const name = $('#password-dialog').dataset.user;
  const [password, again] = [$('#pw-new').value, $('#pw-again').value];
  const problem = password.length < 8 ? 'At least 8 characters.' : password !== again ? 'The two passwords differ.' : '';
  $('#password-error').textContent = problem;
  if (problem) return;
  $('#password-dialog').close();
  await change(name, { password }, 'password set');
});
$('#password-cancel').addEventListener('click', () => $('#password-dialog').close());

async function loadTokens() {
  const { tokens } = await api('/tokens');
  $('#tokens-table tbody').replaceChildren(...tokens.map((t) => el('tr', { 'data-token': t.id },
    el('td', {}, t.id), el('td', {}, t.name), el('td', {}, t.role),
    // Who made it (the admin signed in here, or the command line), and whom it acts as.
    el('td', { class: 'made-by' }, t.created_by || '(command line)'), el('td', { class: 'acts-as' }, t.owner || `token:${t.name}`),
    el('td', {}, t.expires_at || 'never'), el('td', {}, t.last_used_at || '–'),
    el('td', {}, t.revoked_at ? `revoked ${t.revoked_at}` : 'active'),
    el('td', {}, t.revoked_at ? '' : el('button', { type: 'button', class: 'secondary', onclick: async () => {
      try { await api(`/tokens/${t.id}`, { method: 'DELETE' }); toast(`Token ${t.name} revoked`); } catch (e) { toast(e.message, { error: true }); }
      await loadTokens();
    } }, 'Revoke')))));
}

$('#user-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  try {
    await api('/users', { method: 'POST', body: { name: $('#u-name').value, role: $('#u-role').value, password: $('#u-password').value } });
    toast(`User ${$('#u-name').value} added`);
    event.target.reset();
  } catch (e) { toast(e.message, { error: true }); }
  await loadUsers();
});

$('#token-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  const days = $('#t-days').value;
  try {
    const user = $('#t-user').value.trim();
    const body = { name: $('#t-name').value, role: $('#t-role').value, ...(days ? { expires_days: Number(days) } : {}), ...(user ? { user } : {}) };
    const created = await api('/tokens', { method: 'POST', body });
    $('#token-value').textContent = created.token;
    $('#token-secret').hidden = false;
    event.target.reset();
  } catch (e) { toast(e.message, { error: true }); }
  await loadTokens();
});

async function start() {
  try {
    ROLES = enumValues(await ready(), 'Role');
  } catch (e) { toast(`Cannot read the API's contract: ${e.message}`, { error: true }); }
  const preset = ROLES.includes(DEFAULT_ROLE) ? DEFAULT_ROLE : ROLES[0];
  for (const select of [$('#u-role'), $('#t-role')]) {
    select.replaceChildren(...ROLES.map((r) => el('option', { value: r, selected: r === preset }, r)));
  }
  await loadUsers();
  await loadTokens();
}

start();
