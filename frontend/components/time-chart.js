// @ts-check
// A uPlot time series in a Preact component: made once, fed new data with setData (no
// re-creation per sample), resized with its box.
import { html, useEffect, useRef } from "../lib/preact.js";
import uPlot from "../lib/uplot.js";

const HEIGHT_PX = 130;
const CLOCK = new Intl.DateTimeFormat(undefined, { hour: "2-digit", minute: "2-digit", second: "2-digit", hour12: false });

/**
 * @param {{title: string, series: {label: string, stroke: string, dash?: number[],
 *   width?: number, stepped?: boolean}[], data: (number | null)[][], yRange?: [number, number],
 *   yMinSpan?: number, yValues?: (v: number) => string, ySplits?: number[], ySize?: number,
 *   testid?: string}} props
 *   data: [x seconds (unix), ...one array per series]; yRange fixes the axis; yMinSpan keeps
 *   at least ±that around 0 (so noise around 0 is not blown up to fill the chart)
 */
export function TimeChart({ title, series, data, yRange, yMinSpan, yValues, ySplits, ySize, testid }) {
  const box = useRef(/** @type {HTMLDivElement | null} */ (null));
  const plot = useRef(/** @type {any} */ (null));

  useEffect(() => {
    const el = box.current;
    if (!el) return;
    const opts = {
      width: Math.max(200, el.clientWidth),
      height: HEIGHT_PX,
      cursor: { drag: { x: false, y: false } },
      scales: {
        x: { time: true },
        y: yRange
          ? { range: yRange }
          : yMinSpan
            ? { range: (_u, min, max) => [Math.min(min ?? 0, -yMinSpan), Math.max(max ?? 0, yMinSpan)] }
            : { auto: true },
      },
      legend: { show: false },
      axes: [
        {
          stroke: "#000",
          grid: { stroke: "#ccc" },
          font: "13px system-ui",
          size: 32,
          space: 90, // px between time labels: "16:49:05" needs ~60
          values: (_u, ticks) => ticks.map((t) => CLOCK.format(new Date(t * 1000))),
        },
        {
          stroke: "#000",
          grid: { stroke: "#ccc" },
          font: "13px system-ui",
          size: ySize ?? 52,
          ...(yValues ? { values: (_u, ticks) => ticks.map(yValues) } : {}),
          ...(ySplits ? { splits: () => ySplits } : {}),
        },
      ],
      series: [
        { label: "time" },
        ...series.map((s) => ({
          label: s.label,
          stroke: s.stroke,
          width: s.width ?? 2,
          dash: s.dash,
          spanGaps: false,
          points: { show: false },
          ...(s.stepped ? { paths: uPlot.paths.stepped({ align: 1 }) } : {}),
        })),
      ],
    };
    plot.current = new uPlot(opts, data, el);
    const ro = new ResizeObserver(() => {
      if (plot.current && el.clientWidth > 0) plot.current.setSize({ width: el.clientWidth, height: HEIGHT_PX });
    });
    ro.observe(el);
    return () => {
      ro.disconnect();
      plot.current?.destroy();
      plot.current = null;
    };
  }, []);

  useEffect(() => {
    plot.current?.setData(data);
  }, [data]);

  return html`<div class="chart" data-testid=${testid}>
    <h3>
      ${title}
      ${series.map(
        (s) => html` <span class="key" style=${{ borderColor: s.stroke, borderStyle: s.dash ? "dashed" : "solid" }}></span>${s.label}`,
      )}
    </h3>
    <div ref=${box}></div>
  </div>`;
}
