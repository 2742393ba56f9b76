// Tables that fit a phone: every cell of a `table.stack` carries its column's heading as
// `data-label`, so that on a narrow screen the stylesheet shows each row as a card of
// "heading: value" lines instead of a table scrolling sideways and hiding its columns. Tables
// are filled by the pages' scripts at any time, so a table is labelled again whenever its rows change.

/**
 * The label of each column from a header row's cells ({text, span}): a cell spanning n columns
 * labels all n.
 */
export function columnLabels(cells) {
  return cells.flatMap(({ text, span }) => Array(Math.max(1, span || 1)).fill(text.trim().replace(/\s+/g, ' ')));
}

/** Labels the body cells of `table` that have no label yet, from its last header row. */
export function labelCells(table) {
  const head = table.tHead && table.tHead.rows[table.tHead.rows.length - 1];
  if (!head) return;
  const labels = columnLabels([...head.cells].map((c) => ({ text: c.textContent, span: c.colSpan })));
  for (const body of table.tBodies) {
    for (const row of body.rows) {
      let column = 0;
      for (const cell of row.cells) {
        if (!cell.hasAttribute('data-label') && labels[column]) cell.setAttribute('data-label', labels[column]);
        column += cell.colSpan || 1;
      }
    }
  }
}

/** Labels every `table.stack` of the page now and whenever its rows or headings change. */
function watchTables() {
  for (const table of document.querySelectorAll('table.stack')) {
    labelCells(table);
    new MutationObserver(() => labelCells(table)).observe(table, { childList: true, subtree: true });
  }
}

if (typeof document !== 'undefined') watchTables();
