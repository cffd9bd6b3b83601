// @ts-check
// A clip's telemetry, frame by frame, on the clip's own time axis (seconds from the
// trigger): the model's heading φ and ratio d with their ±σ band and the labels stored for
// the clip's frames, the EKF's estimate, the speed, and the safety state. A cursor marks the
// frame on screen; tapping or dragging on a chart goes to the frame at that time.
// Plain SVG: a clip is a few hundred frames, drawn once; only the cursor moves.
//
//   <${ClipCharts} frames=${clip.frames} t0=${clip.trigger_stamp_s} index=${i}
//     labels=${labelsByFrame} onSeek=${(i) => …} />

import { html, useMemo, useRef } from "../lib/preact.js";
import { useWidth } from "./forest.js";

const CHART_H = 120;
const PAD = { left: 56, right: 12, top: 8, bottom: 22 };
// cropfollow/messages.py SafetyState, in order of severity, and how each is drawn
export const SAFETY_STYLE = {
  nominal: { fill: "#0b5d1e", text: "#fff" },
  slow: { fill: "#ffd400", text: "#000" },
  stop: { fill: "#c2410c", text: "#fff" },
  help: { fill: "#b00000", text: "#fff" },
  estop: { fill: "#000", text: "#fff" },
};

const RATIO_RANGE = [0, 1];
const SPEED_RANGE_MPS = [0, 1.2];
const NO_DOTS = [];
const num = (v) => typeof v === "number" && Number.isFinite(v);

/** "M x y L x y …" through the finite points; a gap where a value is missing. */
function path(xs, ys) {
  let d = "";
  let pen = false;
  for (let i = 0; i < xs.length; i++) {
    if (!num(ys[i])) {
      pen = false;
      continue;
    }
    d += `${pen ? "L" : "M"}${xs[i].toFixed(1)} ${ys[i].toFixed(1)}`;
    pen = true;
  }
  return d;
}

/** The ±σ band as one closed path per run of frames that have both. */
function band(xs, lo, hi) {
  let d = "";
  let run = [];
  const flush = () => {
    if (run.length > 1) {
      d += "M" + run.map((i) => `${xs[i].toFixed(1)} ${hi[i].toFixed(1)}`).join("L");
      d += "L" + run.slice().reverse().map((i) => `${xs[i].toFixed(1)} ${lo[i].toFixed(1)}`).join("L") + "Z";
    }
    run = [];
  };
  for (let i = 0; i < xs.length; i++) {
    if (num(lo[i]) && num(hi[i])) run.push(i);
    else flush();
  }
  flush();
  return d;
}

function niceStep(span) {
  const raw = span / 4;
  const p = 10 ** Math.floor(Math.log10(raw));
  return [1, 2, 5, 10].map((m) => m * p).find((s) => s >= raw) ?? p * 10;
}

function ticks(lo, hi) {
  const step = niceStep(hi - lo || 1);
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + 1e-9; v += step) out.push(Math.round(v / step) * step);
  return out;
}

/** One chart: series of {values, color, dash?, band?: [lo, hi]} and label dots. */
function Chart({ title, testid, width, ts, x, series, dots, yRange, minSpan, unit, cursorX, onSeekX }) {
  const ref = useRef(/** @type {SVGSVGElement | null} */ (null));
  const drawn = useMemo(() => {
    const all = series.flatMap((s) => [...s.values, ...(s.band ? [...s.band[0], ...s.band[1]] : [])]);
    all.push(...dots.map((d) => d.v));
    const finite = all.filter(num);
    let [lo, hi] = yRange ?? [Math.min(...finite, -minSpan), Math.max(...finite, minSpan)];
    if (!finite.length && !yRange) [lo, hi] = [-minSpan, minSpan];
    if (hi - lo < 1e-9) hi = lo + 1;
    const y = (v) => PAD.top + ((hi - v) / (hi - lo)) * (CHART_H - PAD.top - PAD.bottom);
    const xs = ts.map(x);
    return {
      y,
      ticks: ticks(lo, hi),
      paths: series.map((s) => ({
        d: path(xs, s.values.map((v) => (num(v) ? y(v) : null))),
        band: s.band ? band(xs, s.band[0].map((v) => (num(v) ? y(v) : null)), s.band[1].map((v) => (num(v) ? y(v) : null))) : "",
        color: s.color,
        dash: s.dash,
      })),
    };
  }, [series, dots, width, yRange]);

  const seek = (e) => {
    if (e.type === "pointermove" && !(e.buttons & 1)) return;
    const m = ref.current?.getScreenCTM();
    if (!m) return;
    onSeekX(new DOMPoint(e.clientX, e.clientY).matrixTransform(m.inverse()).x);
  };
  return html`<div class="clip-chart" data-testid=${testid}>
    <h3>${title} ${series.map((s) => html` <span class="key" style=${{ borderColor: s.color, borderStyle: s.dash ? "dashed" : "solid" }}></span>${s.label}`)}
      ${dots.length > 0 && html` <span class="dot-key"></span>label`}</h3>
    <svg ref=${ref} viewBox=${`0 0 ${width} ${CHART_H}`} width=${width} height=${CHART_H}
      onPointerDown=${seek} onPointerMove=${seek} role="img" aria-label=${title}>
      ${drawn.ticks.map(
        (t) => html`<g key=${t}>
          <line x1=${PAD.left} x2=${width - PAD.right} y1=${drawn.y(t)} y2=${drawn.y(t)} stroke="#ccc" />
          <text x=${PAD.left - 6} y=${drawn.y(t) + 5} text-anchor="end" font-size="13" font-weight="600">${+t.toFixed(3)}${unit}</text>
        </g>`,
      )}
      ${drawn.paths.map((p) => p.band && html`<path d=${p.band} fill=${p.color} fill-opacity="0.18" />`)}
      ${drawn.paths.map(
        (p) => html`<path d=${p.d} fill="none" stroke=${p.color} stroke-width="2.5" stroke-dasharray=${p.dash ? "6 4" : undefined} />`,
      )}
      ${dots.map(
        (d) => html`<rect x=${x(d.t) - 5} y=${drawn.y(d.v) - 5} width="10" height="10" fill="#000" stroke="#fff"
          stroke-width="1.5" transform=${`rotate(45 ${x(d.t)} ${drawn.y(d.v)})`} />`,
      )}
      <line x1=${cursorX} x2=${cursorX} y1=${PAD.top} y2=${CHART_H - PAD.bottom} stroke="#000" stroke-width="2.5" />
    </svg>
  </div>`;
}

/**
 * @param {{frames: any[], t0: number | null, index: number, labels: Map<number, any>,
 *   onSeek: (index: number) => void}} props
 */
export function ClipCharts({ frames, t0, index, labels, onSeek }) {
  const [ref, width] = useWidth(600);
  const origin = t0 ?? frames[0]?.stamp_s ?? 0;
  const ts = useMemo(() => frames.map((f) => f.stamp_s - origin), [frames, origin]);
  const lo = Math.min(ts[0] ?? 0, 0), hi = Math.max(ts[ts.length - 1] ?? 1, 0);
  const x = (t) => PAD.left + ((t - lo) / (hi - lo || 1)) * (width - PAD.left - PAD.right);
  const seekX = (px) => {
    const t = lo + ((px - PAD.left) / (width - PAD.left - PAD.right)) * (hi - lo);
    let best = 0;
    for (let i = 0; i < ts.length; i++) if (Math.abs(ts[i] - t) < Math.abs(ts[best] - t)) best = i;
    onSeek(best);
  };
  const s = useMemo(() => {
    const col = (f) => frames.map(f);
    const p = (k) => col((fr) => fr.perception?.[k] ?? null);
    const e = (k) => col((fr) => fr.estimate?.[k] ?? null);
    const plusMinus = (v, sd, sign) => v.map((x, i) => (num(x) && num(sd[i]) ? x + sign * sd[i] : null));
    const h = p("heading_deg"), sh = p("sigma_heading_deg"), d = p("distance_ratio"), sd = p("sigma_ratio");
    const dots = (k) =>
      [...labels.values()].filter((l) => ts[l.frame_index] !== undefined).map((l) => ({ t: ts[l.frame_index], v: l[k] }));
    return {
      heading: [
        { label: "model φ ± σ", values: h, color: "#0a3d91", band: [plusMinus(h, sh, -1), plusMinus(h, sh, 1)] },
        { label: "EKF", values: e("heading_deg"), color: "#555", dash: true },
      ],
      ratio: [
        { label: "model d ± σ", values: d, color: "#0b5d1e", band: [plusMinus(d, sd, -1), plusMinus(d, sd, 1)] },
        { label: "EKF", values: e("distance_ratio"), color: "#555", dash: true },
      ],
      speed: [
        { label: "odometry", values: col((fr) => fr.odometry?.speed_mps ?? null), color: "#000" },
        { label: "commanded", values: col((fr) => fr.command?.speed_mps ?? null), color: "#c2410c", dash: true },
      ],
      headingDots: dots("heading_deg"),
      ratioDots: dots("distance_ratio"),
    };
  }, [frames, labels, ts]);
  const cursorX = x(ts[index] ?? 0);
  const common = { width, ts, x, cursorX, onSeekX: seekX };
  // the safety state: a strip coloured by state, its word where it changes
  const runs = [];
  frames.forEach((f, i) => {
    const last = runs[runs.length - 1];
    if (last && last.state === f.safety) last.to = i;
    else runs.push({ state: f.safety ?? "unknown", from: i, to: i });
  });
  const edge = (i) => (i >= ts.length - 1 ? x(ts[ts.length - 1]) : (x(ts[i]) + x(ts[i + 1])) / 2);
  return html`<div class="clip-charts" ref=${ref} data-testid="clip-charts">
    <${Chart} title="Heading (°):" testid="chart-heading" series=${s.heading} dots=${s.headingDots} minSpan=${5} unit="°" ...${common} />
    <${Chart} title="Lane position d (0 left row, 1 right row):" testid="chart-ratio" series=${s.ratio} dots=${s.ratioDots}
      yRange=${RATIO_RANGE} minSpan=${0.5} unit="" ...${common} />
    <${Chart} title="Speed (m/s):" testid="chart-speed" series=${s.speed} dots=${NO_DOTS} yRange=${SPEED_RANGE_MPS} minSpan=${1} unit="" ...${common} />
    <div class="clip-chart" data-testid="chart-safety">
      <h3>Safety state</h3>
      <svg viewBox=${`0 0 ${width} 58`} width=${width} height="58" role="img" aria-label="safety state"
        onPointerDown=${(e) => {
          const m = /** @type {SVGSVGElement} */ (e.currentTarget).getScreenCTM();
          if (m) seekX(new DOMPoint(e.clientX, e.clientY).matrixTransform(m.inverse()).x);
        }}>
        ${runs.map((r) => {
          const x1 = r.from === 0 ? x(ts[0]) : edge(r.from - 1), x2 = edge(r.to);
          const st = SAFETY_STYLE[r.state] ?? { fill: "#888", text: "#000" };
          return html`<g key=${r.from}>
            <rect x=${x1} y="4" width=${Math.max(1, x2 - x1)} height="30" fill=${st.fill} stroke="#000" />
            ${x2 - x1 > 50 && html`<text x=${x1 + 6} y="25" font-size="14" font-weight="800" fill=${st.text}>${r.state}</text>`}
          </g>`;
        })}
        <line x1=${x(0)} x2=${x(0)} y1="0" y2="40" stroke="#b00000" stroke-width="3" stroke-dasharray="5 3" />
        <text x=${x(0)} y="54" font-size="13" font-weight="800" text-anchor="middle" fill="#b00000">trigger</text>
        <line x1=${cursorX} x2=${cursorX} y1="0" y2="40" stroke="#000" stroke-width="3" />
        <text x=${PAD.left - 6} y="54" font-size="13" text-anchor="end" font-weight="600">${(lo).toFixed(1)} s</text>
        <text x=${width - PAD.right} y="54" font-size="13" text-anchor="end" font-weight="600">+${hi.toFixed(1)} s</text>
      </svg>
    </div>
  </div>`;
}
