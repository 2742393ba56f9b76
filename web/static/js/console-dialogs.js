// The console's confirmations: not modal (a modal dialog makes the rest of the page inert, E-STOP
// included); a backdrop below them and below E-STOP catches every other click.

import { $ } from './common.js';

/**
 * Asks before a risky action; resolves true if the technician confirms. Esc cancels, and E-STOP
 * closes it as "estop".
 */
export async function askFirst(title, text, confirmLabel) {
  const dialog = $('#unstable-dialog');
  $('#unstable-title').textContent = title;
  $('#unstable-text').textContent = text;
  $('#launch-anyway').textContent = confirmLabel;
  dialog.returnValue = '';
  $('#dialog-backdrop').hidden = false;
  dialog.show();
  dialog.querySelector('[autofocus]')?.focus();
  const choice = await new Promise((resolve) => dialog.addEventListener('close', () => resolve(dialog.returnValue), { once: true }));
  $('#dialog-backdrop').hidden = true;
  return choice === 'confirm';
}

/** Closes every open confirmation as declined (an E-STOP was pressed). */
export function closeDialogs(why) {
  for (const dialog of document.querySelectorAll('dialog.confirm[open]')) dialog.close(why);
  $('#dialog-backdrop').hidden = true;
}
