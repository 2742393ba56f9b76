// The sign-in page: a user name and password to POST /api/v1/session, then back where the user was
// (the server's answer says where: a path on this server, never another site).

import { $, api } from './common.js';

/**
 * `next` if, read as the browser reads a URL, it is a page of this origin; else `/`. The server
 * already checked it; this keeps the script from ever sending a browser elsewhere by itself.
 */
export function sameOriginPath(next) {
  if (typeof next !== 'string' || !next.startsWith('/') || next.startsWith('//') || /[\\\u0000-\u001f\u007f]/.test(next)) {
    return '/';
  }
  try {
    const url = new URL(next, location.origin);
    return url.origin === location.origin ? url.pathname + url.search + url.hash : '/';
  } catch {
    return '/';
  }
}

$('#login-form').addEventListener('submit', async (event) => {
  event.preventDefault();
  const error = $('#login-error');
  error.hidden = true;
  $('#login-submit').disabled = true;
  try {
    const next = $('#login-form').dataset.next || '/';
    const answer = await api('/session', {
      method: 'POST',
      body: { user: $('#login-user').value, password: $('#login-password').value, next },
    });
    location.assign(sameOriginPath(answer?.next ?? '/'));
  } catch (e) {
    error.textContent = e.status === 401 ? 'Wrong user name or password.' : e.message;
    error.hidden = false;
    $('#login-password').select();
  } finally {
    $('#login-submit').disabled = false;
  }
});
