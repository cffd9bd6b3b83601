// @ts-check
// A sortable table with CSV export of exactly what is shown: the same columns, the same
// order (sorted as on screen), the same text in each cell.
//
//   <DataTable columns=${[{key: "cause", label: "Cause"},
//                         {key: "distance_m", label: "Distance (m)", numeric: true,
//                          format: (r) => r.distance_m.toFixed(1)}]}
//     rows=${items} rowKey=${(r) => r.id} filename="interventions.csv"
//     onRowClick=${(r) => …} initialSort=${{key: "time_utc", desc: true}} />
//
// A column's `value(row)` gives what it sorts by (default row[key]); `format(row)` the text
// shown and exported (default String(value)); `render(row)`, when given, what the cell shows
// instead (a link or a button), the CSV keeping `format`'s text; `csv: false` leaves a
// column (a link to elsewhere) out of the CSV.

import { html, useMemo, useState } from "../lib/preact.js";

/** @typedef {{key: string, label: string, numeric?: boolean, value?: (r: any) => any,
 *   format?: (r: any) => string, render?: (r: any) => any, csv?: boolean}} Column */

/** @param {Column} c @param {any} r */
const valueOf = (c, r) => (c.value ? c.value(r) : r[c.key]);
/** @param {Column} c @param {any} r @returns {string} */
export function cellText(c, r) {
  if (c.format) return c.format(r);
  const v = valueOf(c, r);
  return v === null || v === undefined ? "" : String(v);
}

/** @param {any} a @param {any} b */
function compare(a, b) {
  const na = a === null || a === undefined || a === "";
  const nb = b === null || b === undefined || b === "";
  if (na || nb) return na && nb ? 0 : na ? 1 : -1; // blanks last either way
  if (typeof a === "number" && typeof b === "number") return a - b;
  return String(a).localeCompare(String(b), undefined, { numeric: true });
}

/** Rows in the table's order. @param {any[]} rows @param {Column[]} columns
 * @param {{key: string, desc: boolean} | null} sort */
export function sortRows(rows, columns, sort) {
  const col = sort && columns.find((c) => c.key === sort.key);
  if (!col || !sort) return rows;
  const out = rows.slice();
  out.sort((x, y) => {
    const c = compare(valueOf(col, x), valueOf(col, y));
    return sort.desc ? -c : c;
  });
  return out;
}

/** RFC 4180 CSV: a field with a comma, quote or line break is quoted, quotes doubled. */
export function csvField(s) {
  return /[",\r\n]/.test(s) ? `"${s.replace(/"/g, '""')}"` : s;
}

/** The CSV of a table as shown. @param {Column[]} columns @param {any[]} rows */
export function toCsv(columns, rows) {
  columns = columns.filter((c) => c.csv !== false);
  const lines = [columns.map((c) => csvField(c.label))];
  for (const r of rows) lines.push(columns.map((c) => csvField(cellText(c, r))));
  return lines.map((l) => l.join(",")).join("\r\n") + "\r\n";
}

/** Save text as a file from the page itself (a blob URL: nothing leaves the origin). */
export function download(filename, text, type = "text/csv;charset=utf-8") {
  const url = URL.createObjectURL(new Blob([text], { type }));
  const a = document.createElement("a");
  a.href = url;
  a.download = filename;
  document.body.appendChild(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 1000);
}

/**
 * @param {{columns: Column[], rows: any[], rowKey: (r: any) => string | number,
 *   filename?: string, caption?: string, empty?: string, onRowClick?: (r: any) => void,
 *   selectedKey?: string | number | null, initialSort?: {key: string, desc: boolean},
 *   testid?: string}} props
 */
export function DataTable({
  columns, rows, rowKey, filename, caption, empty = "Nothing to show.", onRowClick,
  selectedKey, initialSort, testid = "data-table",
}) {
  const [sort, setSort] = useState(initialSort || null);
  const shown = useMemo(() => sortRows(rows, columns, sort), [rows, columns, sort]);
  const sortBy = (key) =>
    setSort((s) => (s && s.key === key ? { key, desc: !s.desc } : { key, desc: false }));
  return html`<div class="data-table" data-testid=${testid}>
    <div class="table-tools">
      ${caption && html`<strong class="caption">${caption}</strong>`}
      <span class="muted">${shown.length} ${shown.length === 1 ? "row" : "rows"}</span>
      ${filename &&
      html`<button type="button" class="btn small secondary" data-testid="csv-export"
        disabled=${shown.length === 0}
        onClick=${() => download(filename, toCsv(columns, shown))}>Export CSV</button>`}
    </div>
    <div class="table-scroll">
      <table>
        <thead>
          <tr>
            ${columns.map((c) => {
              const on = sort && sort.key === c.key;
              const dir = on ? (sort.desc ? "descending" : "ascending") : "none";
              return html`<th class=${c.numeric ? "num" : ""} aria-sort=${dir}>
                <button type="button" class="sort" onClick=${() => sortBy(c.key)}>
                  ${c.label}${on ? (sort.desc ? " ▼" : " ▲") : ""}
                </button>
              </th>`;
            })}
          </tr>
        </thead>
        <tbody>
          ${shown.length === 0 &&
          html`<tr><td colspan=${columns.length} class="muted">${empty}</td></tr>`}
          ${shown.map((r) => {
            const k = rowKey(r);
            return html`<tr
              key=${k}
              class=${(onRowClick ? "pickable" : "") + (selectedKey === k ? " selected" : "")}
              tabindex=${onRowClick ? 0 : undefined}
              onClick=${onRowClick ? () => onRowClick(r) : undefined}
              onKeyDown=${onRowClick ? (e) => e.key === "Enter" && onRowClick(r) : undefined}
            >
              ${columns.map((c) => html`<td class=${c.numeric ? "num" : ""}>${c.render ? c.render(r) : cellText(c, r)}</td>`)}
            </tr>`;
          })}
        </tbody>
      </table>
    </div>
  </div>`;
}
