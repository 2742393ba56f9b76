// Unit tests of js/tables.js: the column labels a phone's stacked table shows beside each value.

import { test } from 'node:test';
import assert from 'node:assert/strict';
import { columnLabels } from '../static/js/tables.js';

test('each column takes its heading, a spanning heading labels every column it spans', () => {
  const labels = columnLabels([{ text: ' Run ', span: 1 }, { text: 'Gains\n  (Kp, Ki)', span: 2 }, { text: '', span: 1 }]);
  assert.deepEqual(labels, ['Run', 'Gains (Kp, Ki)', 'Gains (Kp, Ki)', '']);
});
