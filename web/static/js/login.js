// The sign-in page: a user name and password to POST /api/v1/session, then back where the user was.

import { $, api } from './common.js';

$('#login-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  const error = $('#login-error');
  error.hidden = true;
  $('#login-submit').disabled = true;
  try {
    await api('/session', { method: 'POST', body: { user: $('#login-user').value, password: $('#login-password').value } });
    location.assign($('#login-form').dataset.next || '/');
  } catch (e) {
    error.textContent = e.status === 401 ? 'Wrong user name or password.' : e.message;
    error.hidden = false;
    $('#login-password').select();
  } finally {
    $('#login-submit').disabled = false;
  }
});
