// Every signed-in page: the navigation bar's Sign out.

import { api } from './common.js';

document.getElementById('sign-out')?.addEventListener('click', async () => {
  try { await api('/session', { method: 'DELETE' }); } finally { location.assign('/login'); }
});
