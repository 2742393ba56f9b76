// Every signed-in page: the navigation bar's Sign out, and, for a user who signed in by a one-time
// link (the first start's, or `muscle-lab sign-in-link`), a banner asking them to set a password
// (PUT /api/v1/session/password) until they do.

import { api, el, toast } from './common.js';
import './tables.js'; // every page's tables fit a phone

document.getElementById('sign-out')?.addEventListener('click', async () => {
  try { await api('/session', { method: 'DELETE' }); } finally { location.assign('/login'); }
});

/** The banner and its form: a new password twice, at least 8 characters. */
function askForPassword(hasOne) {
  const password = el('input', { id: 'set-password-new', type: 'password', autocomplete: 'new-password', minlength: '8', required: true });
  const again = el('input', { id: 'set-password-again', type: 'password', autocomplete: 'new-password', minlength: '8', required: true });
  const error = el('p', { id: 'set-password-error', class: 'error', role: 'alert', hidden: true });
  const form = el('form', { id: 'set-password', class: 'panel login', 'aria-labelledby': 'set-password-heading' },
    el('p', { id: 'set-password-heading', class: 'banner' },
      hasOne
        ? 'You signed in with a one-time link: set a new password now, if you have lost yours.'
        : 'You signed in with a one-time link and have no password yet: set one now, or you cannot sign in again.'),
    el('div', { class: 'field' }, el('label', { for: 'set-password-new' }, 'New password (at least 8 characters)'), password),
    el('div', { class: 'field' }, el('label', { for: 'set-password-again' }, 'The same again'), again),
    el('div', { class: 'buttons' }, el('button', { type: 'submit', id: 'set-password-submit' }, 'Set password')),
    error);
  form.addEventListener('submit', async (event) => {
    event.preventDefault();
    error.hidden = true;
    if (password.value !== again.value) {
      error.textContent = 'The two passwords differ.';
      error.hidden = false;
      return;
    }
    try {
      await api('/session/password', { method: 'PUT', body: { password: password.value } });
      form.remove();
      toast('Password set; your other sessions have been signed out.');
    } catch (e) {
      error.textContent = e.message;
      error.hidden = false;
    }
  });
  document.getElementById('main')?.prepend(form);
}

if (document.getElementById('who')) {
  api('/session').then((me) => {
    if (me?.password_set === false || me?.by_link) askForPassword(me.password_set === true);
  }).catch(() => {});
}
