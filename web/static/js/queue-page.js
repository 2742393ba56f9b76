// The /queue page: one rig's queue at a time (see queue.js).

import { $ } from './common.js';
import { mountQueue } from './queue.js';

const select = $('#queue-rig');
const refresh = mountQueue($('#queue-panel'), () => select.value);
select.addEventListener('change', refresh);
