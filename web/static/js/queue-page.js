// The /queue page: one rig's queue at a time (see queue.js).

import { $, ready, toast } from './common.js';
import { mountQueue } from './queue.js';

ready().catch((e) => toast(`Cannot read the API's contract: ${e.message}`, { error: true })).then(() => {
  const select = $('#queue-rig');
  const refresh = mountQueue($('#queue-panel'), () => select.value);
  select.addEventListener('change', refresh);
});
