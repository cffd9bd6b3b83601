// @ts-check
// A forest plot as our own SVG: one row per group, a point (metres per intervention) and a
// whisker (its 95% interval). A group with no interventions has no point and no upper
// bound: its whisker runs from the lower bound off the right edge as an arrow, labelled.
// Rows are tap targets (≥ 48 px) when `onSelect` is given: the dashboard drills down.
//
//   <ForestPlot groups=${[{key, label, point, low, high, detail}]} onSelect=${(g) => …}
//     selected=${key} unit="m / intervention" />
//
// point / high: null (or Infinity) when unknown; low: a number (0 allowed).

import { html, useEffect, useRef, useState } from "../lib/preact.js";

const ROW_PX = 52; // one group's row: a touch target with room for the label
const LABEL_FRACTION = 0.3; // of the width for group labels (at least LABEL_MIN_PX)
const LABEL_MIN_PX = 110;
const VALUE_PX = 210; // right-hand column: the point and interval as text
const AXIS_PX = 44;
const PAD_PX = 10;

/** @typedef {{key: string, label: string, point: number | null, low: number | null,
 *   high: number | null, detail?: string}} ForestGroup */

/** A tick step of 1, 2 or 5 × 10^k giving about `count` ticks up to `max`. */
export function niceTicks(max, count = 5) {
  if (!(max > 0)) return [0];
  const raw = max / count;
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * mag).find((s) => s >= raw) ?? 10 * mag;
  const ticks = [];
  for (let t = 0; t <= max + step * 1e-9; t += step) ticks.push(Math.round(t / step) * step);
  return ticks;
}

/** "1 234" or "12.5": metres for people, few digits. @param {number | null} m */
export function formatMetres(m) {
  if (m === null || m === undefined || !Number.isFinite(m)) return "—";
  if (m === 0) return "0";
  if (m >= 100) return Math.round(m).toLocaleString("en-GB");
  if (m >= 10) return m.toFixed(1);
  return m.toFixed(2);
}

const finite = (v) => typeof v === "number" && Number.isFinite(v);

/** The axis's end: the largest finite value drawn, with headroom. @param {ForestGroup[]} groups */
export function axisMax(groups) {
  const values = groups.flatMap((g) => [g.point, g.low, g.high]).filter(finite);
  const top = Math.max(0, ...values);
  return top > 0 ? top * 1.08 : 1;
}

/** The pixel width of the element `ref` is put on, kept current. */
export function useWidth(fallback = 800) {
  const ref = useRef(/** @type {HTMLDivElement | null} */ (null));
  const [width, setWidth] = useState(fallback);
  useEffect(() => {
    const el = ref.current;
    if (!el) return;
    const update = () => setWidth(Math.max(300, Math.floor(el.clientWidth || fallback)));
    update();
    const ro = new ResizeObserver(update);
    ro.observe(el);
    return () => ro.disconnect();
  }, []);
  return [ref, width];
}

/**
 * @param {{groups: ForestGroup[], unit?: string, onSelect?: (g: ForestGroup) => void,
 *   selected?: string | null, title?: string}} props
 */
export function ForestPlot({ groups, unit = "metres per intervention", onSelect, selected, title }) {
  const [ref, width] = useWidth();
  const narrow = width < 560; // a phone: label and values on a line above the whisker
  const labelW = narrow ? 0 : Math.max(LABEL_MIN_PX, Math.round(width * LABEL_FRACTION));
  const valueW = narrow ? 0 : VALUE_PX;
  const x0 = labelW + PAD_PX;
  const x1 = width - valueW - PAD_PX - 14; // room for an arrow head
  const max = axisMax(groups);
  const ticks = niceTicks(max, narrow ? 3 : 6);
  const scale = (v) => x0 + ((x1 - x0) * Math.min(v, max)) / max;
  const height = groups.length * ROW_PX + AXIS_PX + PAD_PX;

  const row = (g, i) => {
    const mid = PAD_PX + i * ROW_PX + ROW_PX / 2;
    const y = narrow ? mid + 12 : mid; // the whisker's line
    const open = !finite(g.high); // no upper bound: no interventions in this group
    const low = finite(g.low) ? /** @type {number} */ (g.low) : 0;
    const lx = scale(low);
    const hx = open ? x1 + 10 : scale(/** @type {number} */ (g.high));
    const text = finite(g.point)
      ? `${formatMetres(g.point)} (${formatMetres(g.low)}–${formatMetres(g.high)})`
      : `≥ ${formatMetres(g.low)}, none yet`;
    const isSel = selected !== undefined && selected !== null && selected === g.key;
    return html`<g
      class=${"forest-row" + (isSel ? " selected" : "") + (onSelect ? " pickable" : "")}
      data-testid="forest-row"
      data-key=${g.key}
      role=${onSelect ? "button" : undefined}
      tabindex=${onSelect ? 0 : undefined}
      aria-label=${`${g.label}: ${text} ${unit}`}
      onClick=${onSelect ? () => onSelect(g) : undefined}
      onKeyDown=${onSelect ? (e) => (e.key === "Enter" || e.key === " ") && onSelect(g) : undefined}
    >
      <rect class="hit" x="0" y=${mid - ROW_PX / 2} width=${width} height=${ROW_PX} />
      ${narrow
        ? html`<text x=${PAD_PX} y=${mid - 6}><tspan class="label">${g.label}</tspan
            ><tspan class="value" dx="8">${text}</tspan></text>`
        : html`<text class="label" x=${labelW} y=${y + 5} text-anchor="end">${g.label}</text>`}
      <line class="whisker" x1=${lx} x2=${open ? x1 : hx} y1=${y} y2=${y} />
      <line class="cap" x1=${lx} x2=${lx} y1=${y - 9} y2=${y + 9} />
      ${open
        ? html`<path class="arrow" d=${`M${x1 - 2},${y - 8} L${x1 + 12},${y} L${x1 - 2},${y + 8} Z`} />`
        : html`<line class="cap" x1=${hx} x2=${hx} y1=${y - 9} y2=${y + 9} />`}
      ${finite(g.point)
        ? html`<rect class="point" x=${scale(/** @type {number} */ (g.point)) - 7} y=${y - 7}
            width="14" height="14" />`
        : !narrow &&
          html`<text class="open-label" x=${Math.min(lx + 8, x1 - 150)} y=${y - 10}
            >no interventions: upper bound ∞</text>`}
      ${!narrow && html`<text class="value" x=${width - valueW} y=${y + 5}>${text}</text>`}
    </g>`;
  };

  const axisY = PAD_PX + groups.length * ROW_PX + 4;
  return html`<div class="forest" ref=${ref}>
    ${title && html`<h3>${title}</h3>`}
    ${groups.length === 0
      ? html`<p class="muted" data-testid="forest-empty">No runs match these filters.</p>`
      : html`<svg width=${width} height=${height} viewBox=${`0 0 ${width} ${height}`}
          role="img" aria-label=${`forest plot of ${unit}, 95% intervals`}>
          ${ticks.map(
            (t) => html`<g class="tick">
              <line x1=${scale(t)} x2=${scale(t)} y1=${PAD_PX} y2=${axisY} />
              <text x=${scale(t)} y=${axisY + 18} text-anchor="middle">${formatMetres(t)}</text>
            </g>`,
          )}
          <line class="axis" x1=${x0} x2=${x1} y1=${axisY} y2=${axisY} />
          <text class="axis-label" x=${(x0 + x1) / 2} y=${axisY + 38} text-anchor="middle"
            >${narrow ? "point and 95% interval" : `${unit} (point and 95% interval)`}</text
          >
          ${groups.map(row)}
        </svg>`}
  </div>`;
}
