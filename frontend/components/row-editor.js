// @ts-check
// A clip frame with lines over it: the model's rows (dashed yellow, what its φ and d imply;
// curved where the camera's lens curves them),
// and the person's annotation (left row, right row, horizon or stalks) whose endpoints are
// dragged by touch, pen or mouse (Pointer Events, one pointer at a time). The SVG's user
// units are the frame's pixels (x right, y down, (0, 0) the centre of the top-left pixel),
// so what is drawn is exactly what is sent; a margin around the frame lets a handle on the
// frame's edge be grabbed whole. While a point is dragged a loupe shows it four times larger
// in the corner away from the finger.
//
//   <${RowEditor} width=${320} height=${240} image=${img} imageUrl=${src} lines=${lines}
//     model=${modelLines} editable onChange=${(lines, done) => …} />

import { html, useEffect, useRef, useState } from "../lib/preact.js";

/** @typedef {import("../lib/rows.js").Lines} Lines */
/** @typedef {import("../lib/rows.js").Point} Point */

const MARGIN_PX = 14; // frame pixels around the frame, for handles on its edge
const HIT_RADIUS_CSS = 26; // a handle's touch target: 52 CSS px across (≥ 48, docs/app.md)
const DOT_RADIUS_CSS = 8;
const LOUPE_ZOOM = 4;
const LOUPE_CSS = 150; // the loupe's side on screen
// Line colours: bright with a black casing, readable on soil, leaves and sky in the sun;
// each line also has its letter (colour is never the only signal)
export const LINE_STYLE = {
  left_row: { color: "#00e5ff", letter: "L", name: "left row" },
  right_row: { color: "#ff4fd8", letter: "R", name: "right row" },
  horizon: { color: "#ffffff", letter: "H", name: "horizon" },
  stalks: { color: "#ff9d00", letter: "S", name: "stalk" },
};
const MODEL_COLOR = "#ffd400";

/** The annotation's segments with their key: [key, index or null, segment]. @param {Lines} lines */
export function segmentsOf(lines) {
  /** @type {[string, number | null, [Point, Point]][]} */
  const out = [
    ["left_row", null, lines.left_row],
    ["right_row", null, lines.right_row],
  ];
  if (lines.horizon) out.push(["horizon", null, lines.horizon]);
  lines.stalks.forEach((s, i) => out.push(["stalks", i, s]));
  return out;
}

/** `lines` with one endpoint moved. @param {Lines} lines @param {string} key
 * @param {number | null} i @param {number} end @param {Point} p @returns {Lines} */
function moved(lines, key, i, end, p) {
  const seg = key === "stalks" ? lines.stalks[/** @type {number} */ (i)] : lines[key];
  /** @type {[Point, Point]} */
  const next = end === 0 ? [p, seg[1]] : [seg[0], p];
  if (key === "stalks") return { ...lines, stalks: lines.stalks.map((s, j) => (j === i ? next : s)) };
  return { ...lines, [key]: next };
}

function Segment({ seg, color, dashed = false, width }) {
  if (seg.length > 2) return html`<${Path} points=${seg} color=${color} dashed=${dashed} width=${width} />`;
  const [[x1, y1], [x2, y2]] = seg;
  return html`<g>
    <line x1=${x1} y1=${y1} x2=${x2} y2=${y2} stroke="#000" stroke-width=${width * 2.2} stroke-linecap="round" />
    <line x1=${x1} y1=${y1} x2=${x2} y2=${y2} stroke=${color} stroke-width=${width}
      stroke-linecap="round" stroke-dasharray=${dashed ? `${width * 4} ${width * 3}` : undefined} />
  </g>`;
}

/** A polyline drawn as Segment draws a line: a model row a lens curves (lib/rows.js
 * modelRowPaths). */
function Path({ points, color, dashed, width }) {
  const pts = points.map(([x, y]) => `${x},${y}`).join(" ");
  return html`<g>
    <polyline points=${pts} fill="none" stroke="#000" stroke-width=${width * 2.2} stroke-linecap="round"
      stroke-linejoin="round" />
    <polyline points=${pts} fill="none" stroke=${color} stroke-width=${width} stroke-linecap="round"
      stroke-linejoin="round" stroke-dasharray=${dashed ? `${width * 4} ${width * 3}` : undefined} />
  </g>`;
}

/** The lines (and the model's) in frame pixels; `unit` is one CSS pixel in frame pixels. */
function Drawing({ lines, model, unit, handles, dragging, frameW, frameH }) {
  const w = 2.6 * unit; // a line 2.6 CSS px wide, ~6 with its casing
  return html`<g>
    ${model &&
    html`<g data-testid="model-lines">
      <${Segment} seg=${model.left_row} color=${MODEL_COLOR} dashed width=${w} />
      <${Segment} seg=${model.right_row} color=${MODEL_COLOR} dashed width=${w} />
    </g>`}
    ${lines &&
    segmentsOf(lines).map(([key, i, seg]) => {
      const st = LINE_STYLE[key];
      const letter = st.letter + (i === null ? "" : i + 1);
      const [[x1, y1], [x2, y2]] = seg;
      // the letter a third of the way along, beside the line, kept inside the frame
      const len = Math.hypot(x2 - x1, y2 - y1) || 1;
      const off = 14 * unit;
      const lx = Math.min(Math.max(x1 + 0.3 * (x2 - x1) - ((y2 - y1) / len) * off, 6 * unit), frameW - 6 * unit);
      const ly = Math.min(Math.max(y1 + 0.3 * (y2 - y1) + ((x2 - x1) / len) * off, 8 * unit), frameH - 8 * unit);
      return html`<g key=${key + i} data-testid=${`line-${key}${i === null ? "" : "-" + i}`}
        data-x1=${x1} data-y1=${y1} data-x2=${x2} data-y2=${y2}>
        <${Segment} seg=${seg} color=${st.color} width=${w} />
        <text x=${lx} y=${ly} font-size=${17 * unit} font-weight="900" fill=${st.color}
          stroke="#000" stroke-width=${4 * unit} paint-order="stroke" text-anchor="middle"
          dominant-baseline="middle">${letter}</text>
        ${handles &&
        [0, 1].map((end) => {
          const [x, y] = seg[end];
          const on = dragging && dragging.key === key && dragging.i === i && dragging.end === end;
          return html`<g class=${"handle" + (on ? " on" : "")} key=${end}
            data-testid=${`handle-${key}${i === null ? "" : "-" + i}-${end}`}
            data-key=${key} data-i=${i ?? ""} data-end=${end} data-x=${x} data-y=${y}>
            <circle cx=${x} cy=${y} r=${HIT_RADIUS_CSS * unit} fill="rgba(0,0,0,0.001)" />
            <circle cx=${x} cy=${y} r=${(on ? DOT_RADIUS_CSS + 3 : DOT_RADIUS_CSS) * unit} fill=${st.color}
              stroke="#000" stroke-width=${2.5 * unit} />
          </g>`;
        })}
      </g>`;
    })}
  </g>`;
}

/**
 * @param {{width: number, height: number, image: HTMLImageElement | null, imageUrl: string | null,
 *   lines: Lines | null, model: {left_row: Point[], right_row: Point[]} | null, editable: boolean,
 *   onChange?: (lines: Lines, done: boolean) => void, note?: string}} props
 */
export function RowEditor({ width, height, image, imageUrl, lines, model, editable, onChange, note }) {
  const canvas = useRef(/** @type {HTMLCanvasElement | null} */ (null));
  const svg = useRef(/** @type {SVGSVGElement | null} */ (null));
  const [cssWidth, setCssWidth] = useState(0);
  const drag = useRef(/** @type {any} */ (null));
  const [dragging, setDragging] = useState(/** @type {any} */ (null));
  const latest = useRef(lines);
  latest.current = lines;

  const vbW = width + 2 * MARGIN_PX, vbH = height + 2 * MARGIN_PX;
  const unit = cssWidth > 0 ? vbW / cssWidth : 1; // frame pixels per CSS pixel

  useEffect(() => {
    const el = svg.current;
    if (!el) return;
    const ro = new ResizeObserver(() => setCssWidth(el.getBoundingClientRect().width));
    ro.observe(el);
    return () => ro.disconnect();
  }, []);

  useEffect(() => {
    const c = canvas.current;
    const ctx = c?.getContext("2d");
    if (!c || !ctx) return;
    if (image) ctx.drawImage(image, 0, 0, width, height);
    else {
      ctx.fillStyle = "#333";
      ctx.fillRect(0, 0, width, height);
    }
  }, [image, width, height]);

  /** Frame pixels of a pointer event. @param {PointerEvent} e @returns {Point} */
  function toFrame(e) {
    const m = /** @type {SVGSVGElement} */ (svg.current).getScreenCTM();
    if (!m) return [0, 0];
    const p = new DOMPoint(e.clientX, e.clientY).matrixTransform(m.inverse());
    return [p.x, p.y];
  }
  const clamp = (v, hi) => Math.min(Math.max(v, -0.5), hi - 0.5);

  function onDown(e) {
    if (!editable || !latest.current || drag.current) return;
    const h = /** @type {Element} */ (e.target).closest?.("[data-key]");
    if (!h) return;
    e.preventDefault();
    const key = h.getAttribute("data-key");
    const iAttr = h.getAttribute("data-i");
    const i = iAttr === "" || iAttr === null ? null : Number(iAttr);
    const end = Number(h.getAttribute("data-end"));
    const seg = key === "stalks" ? latest.current.stalks[/** @type {number} */ (i)] : latest.current[key];
    // the point keeps its offset from the finger: the finger does not hide what it moves
    drag.current = { key, i, end, id: e.pointerId, grab: toFrame(e), start: seg[end] };
    /** @type {SVGSVGElement} */ (svg.current).setPointerCapture(e.pointerId);
    setDragging({ key, i, end, at: seg[end] });
  }
  function onMove(e) {
    const d = drag.current;
    if (!d || e.pointerId !== d.id || !latest.current) return;
    const [x, y] = toFrame(e);
    /** @type {Point} */
    const p = [clamp(d.start[0] + x - d.grab[0], width), clamp(d.start[1] + y - d.grab[1], height)];
    const next = moved(latest.current, d.key, d.i, d.end, p);
    latest.current = next;
    setDragging({ key: d.key, i: d.i, end: d.end, at: p });
    onChange?.(next, false);
  }
  function onUp(e) {
    const d = drag.current;
    if (!d || e.pointerId !== d.id) return;
    drag.current = null;
    setDragging(null);
    if (latest.current) onChange?.(latest.current, true);
  }

  const pct = (v, of) => `${(100 * v) / of}%`;
  const at = dragging?.at;
  const r = LOUPE_CSS * unit / (2 * LOUPE_ZOOM); // frame pixels the loupe shows either side
  const loupeRight = at && at[0] < width / 2; // away from the finger
  const side = LOUPE_CSS * unit;
  return html`<div class=${"frame-view" + (editable ? " editable" : "")}
    style=${{ aspectRatio: `${vbW} / ${vbH}` }} data-testid="frame-view">
    <canvas ref=${canvas} width=${width} height=${height} data-testid="frame-canvas"
      style=${{ left: pct(MARGIN_PX, vbW), top: pct(MARGIN_PX, vbH), width: pct(width, vbW), height: pct(height, vbH) }}></canvas>
    <svg ref=${svg} viewBox=${`${-0.5 - MARGIN_PX} ${-0.5 - MARGIN_PX} ${vbW} ${vbH}`}
      data-testid="row-editor" onPointerDown=${onDown} onPointerMove=${onMove}
      onPointerUp=${onUp} onPointerCancel=${onUp} onLostPointerCapture=${onUp}>
      <rect x="-0.5" y="-0.5" width=${width} height=${height} fill="none" stroke="#000" stroke-width=${unit} />
      <${Drawing} lines=${lines} model=${model} unit=${unit} handles=${editable} dragging=${dragging}
        frameW=${width} frameH=${height} />
      ${at && imageUrl &&
      html`<svg x=${loupeRight ? width - 0.5 - side : -0.5} y="-0.5" width=${side} height=${side}
          viewBox=${`${at[0] - r} ${at[1] - r} ${2 * r} ${2 * r}`} data-testid="loupe" pointer-events="none">
          <rect x=${at[0] - r} y=${at[1] - r} width=${2 * r} height=${2 * r} fill="#1a1a1a" />
          <image href=${imageUrl} x="-0.5" y="-0.5" width=${width} height=${height} preserveAspectRatio="none"
            style=${{ imageRendering: "pixelated" }} />
          <${Drawing} lines=${lines} model=${null} unit=${unit / LOUPE_ZOOM} handles=${false}
            frameW=${width} frameH=${height} />
          ${[-1, 1].map(
            (sgn) => html`<g key=${sgn} stroke-width=${(1.5 * unit) / LOUPE_ZOOM}>
              <line x1=${at[0] + (sgn * 4 * unit) / LOUPE_ZOOM} x2=${at[0] + (sgn * 16 * unit) / LOUPE_ZOOM} y1=${at[1]} y2=${at[1]} stroke="#fff" />
              <line y1=${at[1] + (sgn * 4 * unit) / LOUPE_ZOOM} y2=${at[1] + (sgn * 16 * unit) / LOUPE_ZOOM} x1=${at[0]} x2=${at[0]} stroke="#fff" />
            </g>`,
          )}
          <rect x=${at[0] - r} y=${at[1] - r} width=${2 * r} height=${2 * r} fill="none" stroke="#fff" stroke-width=${(8 * unit) / LOUPE_ZOOM} />
          <rect x=${at[0] - r} y=${at[1] - r} width=${2 * r} height=${2 * r} fill="none" stroke="#000" stroke-width=${(4 * unit) / LOUPE_ZOOM} />
        </svg>`}
    </svg>
    ${note && html`<div class="frame-note">${note}</div>`}
  </div>`;
}
