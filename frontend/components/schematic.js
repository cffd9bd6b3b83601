// @ts-check
// A field's rows as SVG: row index down the page × metres along the row across it. Rows
// done this season are shaded (and say "done"), interventions are red dots where they
// happened, robots are black arrows where they last said they were.
//
// Data: GET /api/v1/fields/{id}/rows (app/schemas/fields.py FieldRows), as is:
//
//   import { FieldSchematic } from "../components/schematic.js";
//   const field = await get(`/fields/${id}/rows`);
//   <FieldSchematic field=${field}
//     robots=${live}            // optional: [{robot_id, name, row, distance_along_row_m,
//                               //   mode}] to draw instead of field.robots (live positions)
//     onPickRow=${(row) => …}   // optional: rows become tap targets (≥ 48 px); row is a
//                               //   FieldRow ({index, name, length_m, done, runs, …})
//     selectedRow=${"3"}        // optional: the picked row's name, outlined
//     maxHeightPx=${480} />     // optional: scrolls inside this height (many rows)
//
// A row whose length is unknown (no GeoJSON) is drawn to the furthest metre anything
// reached on it, dashed. `rowExtentM(field, robots)` gives the x axis's end in metres.

import { html } from "../lib/preact.js";
import { niceTicks, useWidth } from "./forest.js";

const ROW_PX = 36; // one row's band when only looked at
const PICK_ROW_PX = 52; // when rows are tapped: a touch target and a gap
const GUTTER_PX = 86; // row names
const AXIS_PX = 40;
const PAD_PX = 12;

/** @typedef {{robot_id: number, name: string, row: string,
 *   distance_along_row_m: number | null, mode?: string | null}} RobotOnRow */

const num = (v) => (typeof v === "number" && Number.isFinite(v) ? v : 0);

/** The furthest metre along any row: its length, or anything that happened on it. */
export function rowReach(row, robots = []) {
  return Math.max(
    num(row.length_m),
    ...row.interventions.map((i) => num(i.distance_along_row_m)),
    ...robots.filter((b) => b.row === row.name).map((b) => num(b.distance_along_row_m)),
  );
}

/** The x axis's end in metres. @param {any} field FieldRows @param {RobotOnRow[]} [robots] */
export function rowExtentM(field, robots) {
  const rs = robots ?? field.robots ?? [];
  const top = Math.max(0, ...field.rows.map((r) => rowReach(r, rs)));
  return top > 0 ? top * 1.04 : 100;
}

/**
 * @param {{field: any, robots?: RobotOnRow[], onPickRow?: (row: any) => void,
 *   selectedRow?: string | null, maxHeightPx?: number}} props
 */
export function FieldSchematic({ field, robots, onPickRow, selectedRow, maxHeightPx }) {
  const [ref, WIDTH] = useWidth(1000);
  const rs = robots ?? field.robots ?? [];
  const pitch = onPickRow ? PICK_ROW_PX : ROW_PX;
  const extent = rowExtentM(field, rs);
  const x0 = GUTTER_PX;
  const x1 = WIDTH - PAD_PX - 40;
  const sx = (m) => x0 + ((x1 - x0) * Math.max(0, Math.min(m, extent))) / extent;
  const rowsH = field.rows.length * pitch;
  const height = PAD_PX + rowsH + AXIS_PX;
  const axisY = PAD_PX + rowsH + 4;
  const ticks = niceTicks(extent, 6).filter((t) => t <= extent);

  const drawRow = (row) => {
    const y = PAD_PX + row.index * pitch + pitch / 2;
    const known = typeof row.length_m === "number";
    const reach = known ? row.length_m : rowReach(row, rs);
    const picked = selectedRow !== undefined && selectedRow === row.name;
    const label = `row ${row.name}${row.done ? ", done" : ""}${
      known ? `, ${Math.round(row.length_m)} m` : ", length unknown"
    }, ${row.interventions.length} interventions`;
    return html`<g
      class=${"schematic-row" + (row.done ? " done" : "") + (picked ? " selected" : "") +
        (onPickRow ? " pickable" : "")}
      data-testid="schematic-row"
      data-row=${row.name}
      role=${onPickRow ? "button" : undefined}
      tabindex=${onPickRow ? 0 : undefined}
      aria-label=${label}
      onClick=${onPickRow ? () => onPickRow(row) : undefined}
      onKeyDown=${onPickRow ? (e) => (e.key === "Enter" || e.key === " ") && onPickRow(row) : undefined}
    >
      <rect class="hit" x="0" y=${y - pitch / 2} width=${WIDTH} height=${pitch} />
      ${row.done && html`<rect class="done-band" x=${x0} y=${y - pitch / 2 + 3}
        width=${sx(reach) - x0} height=${pitch - 6} />`}
      <text class="row-name" x=${x0 - 10} y=${y + 6} text-anchor="end">${row.name}</text>
      <line class=${"row-line" + (known ? "" : " unknown")} x1=${x0} x2=${sx(reach || extent)}
        y1=${y} y2=${y} />
      ${row.done && html`<text class="done-word" x=${sx(reach) + 6} y=${y + 6}>done</text>`}
      ${row.interventions.map(
        (i) => html`<circle class="intervention" data-testid="schematic-intervention"
          cx=${sx(i.distance_along_row_m)} cy=${y} r="7">
          <title>${i.cause} at ${i.distance_along_row_m.toFixed(1)} m</title>
        </circle>`,
      )}
    </g>`;
  };

  const byName = new Map(field.rows.map((r) => [r.name, r]));
  const drawRobot = (b) => {
    const row = byName.get(b.row);
    if (!row) return null;
    const y = PAD_PX + row.index * pitch + pitch / 2;
    const x = sx(num(b.distance_along_row_m));
    return html`<g class="schematic-robot" data-testid="schematic-robot" data-robot=${b.name}>
      <path d=${`M${x - 12},${y - 12} L${x + 10},${y} L${x - 12},${y + 12} Z`} />
      <text x=${x + 14} y=${y - 8}>${b.name}</text>
      <title>${b.name}: row ${b.row}, ${num(b.distance_along_row_m).toFixed(1)} m</title>
    </g>`;
  };

  if (field.rows.length === 0) {
    return html`<p class="muted" data-testid="schematic-empty">
      No rows known for ${field.name}: no run has named one and the field has no GeoJSON rows.
    </p>`;
  }
  return html`<div class="schematic" ref=${ref}>
    <div class="schematic-scroll" style=${maxHeightPx ? `max-height:${maxHeightPx}px` : ""}>
    <svg viewBox=${`0 0 ${WIDTH} ${height}`} width=${WIDTH} height=${height}
      role="img" aria-label=${`rows of ${field.name}: row by metres along the row`}>
      ${ticks.map(
        (t) => html`<g class="tick">
          <line x1=${sx(t)} x2=${sx(t)} y1=${PAD_PX} y2=${axisY} />
          <text x=${sx(t)} y=${axisY + 20} text-anchor="middle">${Math.round(t)} m</text>
        </g>`,
      )}
      ${field.rows.map(drawRow)}
      ${rs.map(drawRobot)}
    </svg>
    </div>
    <p class="legend">
      <span class="key done-key">done this season</span>
      <span class="key dot-key">intervention</span>
      <span class="key robot-key">robot now</span>
      <span class="key unknown-key">length unknown</span>
    </p>
  </div>`;
}
