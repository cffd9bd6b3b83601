// @ts-check
// Interventions dashboard (fleet managers): metres per intervention with its 95% interval
// as a forest plot, grouped by robot, field, growth stage, model version, system, day or
// week, filtered by time range, field and model; the groups and the interventions as
// tables (CSV export of what is shown); drill-down from a group to its runs (GET /runs with
// the same group_by + group the metrics report) and from a run to its telemetry and
// interventions. The filters live in the URL, so a view can be shared and reloaded.

import { get, getAll } from "../lib/api.js";
import { html, useEffect, useMemo, useRef, useState } from "../lib/preact.js";
import { navigate } from "../lib/router.js";
import { state, useStore } from "../lib/store.js";
import { onCatchUp } from "../lib/stream.js";
import uPlot from "../lib/uplot.js";
import { ForestPlot, formatMetres } from "../components/forest.js";
import { Link } from "../components/nav.js";
import { DataTable } from "../components/table.js";

export const GROUPINGS = [
  ["robot", "Robot"],
  ["field", "Field"],
  ["growth_stage", "Growth stage"],
  ["model_version", "Model version"],
  ["system", "System"],
  ["day", "Day"],
  ["week", "Week"],
];
const DAY_MS = 86_400_000;
const TABLE_MAX = 500; // interventions listed at most (the newest); the API's page limit

/** The API's run filters from the page's query (dates are whole UTC days). */
export function runFilters(q) {
  const f = {};
  if (q.field_id) f.field_id = q.field_id;
  if (q.model_version) f.model_version = q.model_version;
  if (q.from) f.since = `${q.from}T00:00:00Z`;
  if (q.to) f.until = new Date(Date.parse(`${q.to}T00:00:00Z`) + DAY_MS).toISOString();
  return f;
}

const when = (utc) => (utc ? utc.slice(0, 16).replace("T", " ") : "");
const m1 = (v) => (typeof v === "number" ? v.toFixed(1) : "");

function TelemetryChart({ samples }) {
  const box = useRef(/** @type {HTMLDivElement | null} */ (null));
  useEffect(() => {
    const el = box.current;
    if (!el || samples.length < 2) return;
    const t = samples.map((s) => Date.parse(s.time_utc) / 1000);
    const plot = new uPlot(
      {
        width: Math.max(300, el.clientWidth),
        height: 220,
        series: [
          {},
          { label: "heading (°)", stroke: "#0a3d91", width: 2 },
          { label: "d (ratio)", stroke: "#b00000", width: 2, scale: "d" },
        ],
        axes: [{}, { label: "heading °" }, { scale: "d", side: 1, label: "d", grid: { show: false } }],
        scales: { d: { range: [0, 1] } },
      },
      [t, samples.map((s) => s.heading_deg), samples.map((s) => s.distance_ratio)],
      el,
    );
    return () => plot.destroy();
  }, [samples]);
  if (samples.length < 2) return html`<p class="muted">No telemetry stored for this run.</p>`;
  return html`<div class="chart" ref=${box} data-testid="run-telemetry"></div>`;
}

function RunDetail({ runId, robots, fields, onClose }) {
  const [data, setData] = useState(/** @type {any} */ (null));
  const [error, setError] = useState("");
  useEffect(() => {
    let live = true;
    (async () => {
      try {
        const run = await get(`/runs/${runId}`);
        const [items, telemetry] = await Promise.all([
          getAll("/interventions", { run_id: runId }),
          get(`/robots/${run.robot_id}/telemetry`, { run_id: runId, limit: 500 }),
        ]);
        if (live) setData({ run, items, samples: telemetry.items.slice().reverse() });
      } catch (e) {
        if (live) setError(e.message);
      }
    })();
    return () => {
      live = false;
    };
  }, [runId]);
  if (error) return html`<p class="notice error">${error}</p>`;
  if (!data) return html`<p class="muted">Loading run…</p>`;
  const { run, items, samples } = data;
  return html`<section class="panel run-detail" data-testid="run-detail">
    <div class="fleet-head">
      <h2>Run ${run.id.slice(0, 8)}</h2>
      <button type="button" class="btn small secondary" onClick=${onClose}>Close run</button>
    </div>
    <dl class="summary">
      <dt>Robot</dt><dd>${robots.get(run.robot_id)?.name ?? run.robot_id}</dd>
      <dt>Field, row</dt><dd><${Link} href=${`/fields/${run.field_id}`}>${fields.get(run.field_id)?.name ?? run.field_id}</${Link}>, row ${run.row}</dd>
      <dt>Started</dt><dd>${when(run.started_utc)} UTC by ${run.started_by}</dd>
      <dt>Ended</dt><dd>${run.ended_utc ? `${when(run.ended_utc)} (${run.end_reason})` : "still running"}</dd>
      <dt>Distance</dt><dd>${m1(run.distance_m)} m, ${run.interventions} interventions</dd>
      <dt>Model, system</dt><dd>${run.model_version ?? "(none)"}, ${run.system}</dd>
    </dl>
    <p><${Link} href=${`/clips?run_id=${encodeURIComponent(run.id)}`} data-testid="run-clips">This run's clips: watch and label them</${Link}></p>
    <h3>Telemetry (last ${samples.length} samples)</h3>
    <${TelemetryChart} samples=${samples} />
    <${DataTable}
      testid="run-interventions"
      caption="This run's interventions"
      filename=${`run-${run.id.slice(0, 8)}-interventions.csv`}
      rows=${items}
      rowKey=${(r) => r.id}
      columns=${INTERVENTION_COLUMNS(robots)}
      initialSort=${{ key: "distance_along_row_m", desc: false }}
    />
  </section>`;
}

const INTERVENTION_COLUMNS = (robots) => [
  { key: "time_utc", label: "Time (UTC)", format: (r) => when(r.time_utc) },
  { key: "robot", label: "Robot", value: (r) => robots.get(r.robot_id)?.name ?? String(r.robot_id) },
  { key: "cause", label: "Cause", format: (r) => r.cause.replace(/_/g, " ") },
  { key: "run_id", label: "Run", format: (r) => r.run_id.slice(0, 8) },
  { key: "distance_along_row_m", label: "At (m)", numeric: true, format: (r) => m1(r.distance_along_row_m) },
  { key: "model_version", label: "Model", format: (r) => r.model_version ?? "(none)" },
  { key: "initiated_by", label: "By" },
  { key: "note", label: "Note" },
  {
    key: "clips",
    label: "Clips",
    csv: false,
    render: (r) => html`<${Link} href=${`/clips?intervention_id=${r.id}`} data-testid="intervention-clips">clips ›</${Link}>`,
  },
];

export default function Dashboard({ query }) {
  const groupBy = query.group_by || "robot";
  const selected = query.group ?? null;
  const runId = query.run ?? null;
  const filters = runFilters(query);
  const filterKey = JSON.stringify(filters);
  useStore((s) => s.robots.size); // names appear once the fleet has loaded
  const robots = state.robots;
  const [fields, setFields] = useState(/** @type {Map<number, any>} */ (new Map()));
  const [models, setModels] = useState(/** @type {any[]} */ ([]));
  const [report, setReport] = useState(/** @type {any} */ (null));
  const [runs, setRuns] = useState(/** @type {any[] | null} */ (null));
  const [items, setItems] = useState(/** @type {any[] | null} */ (null));
  const [itemsTotal, setItemsTotal] = useState(0);
  const [error, setError] = useState("");
  const [reloads, setReloads] = useState(0);

  const setQuery = (changes) => {
    const next = { ...query, ...changes };
    for (const k of Object.keys(next)) if (next[k] === "" || next[k] === null) delete next[k];
    navigate("/dashboard?" + new URLSearchParams(next), true);
  };

  useEffect(() => {
    Promise.all([getAll("/fields"), getAll("/models")])
      .then(([fs, ms]) => {
        setFields(new Map(fs.map((f) => [f.id, f])));
        setModels(ms);
      })
      .catch((e) => setError(e.message));
    return onCatchUp(() => setReloads((n) => n + 1));
  }, []);

  useEffect(() => {
    let live = true;
    setError("");
    get("/metrics/m-per-intervention", { group_by: groupBy, ...filters })
      .then((r) => live && setReport(r))
      .catch((e) => live && setError(e.message));
    return () => {
      live = false;
    };
  }, [groupBy, filterKey, reloads]);

  useEffect(() => {
    let live = true;
    const group = selected !== null ? { group_by: groupBy, group: selected } : {};
    const { since, until, ...rest } = filters;
    setItems(null);
    get("/interventions", { ...rest, run_since: since, run_until: until, ...group, limit: TABLE_MAX })
      .then((p) => {
        if (!live) return;
        setItems(p.items);
        setItemsTotal(p.total);
      })
      .catch((e) => live && setError(e.message));
    if (selected !== null) {
      setRuns(null);
      getAll("/runs", { ...filters, ...group })
        .then((r) => live && setRuns(r))
        .catch((e) => live && setError(e.message));
    }
    return () => {
      live = false;
    };
  }, [groupBy, selected, filterKey, reloads]);

  const groups = useMemo(
    () =>
      (report?.groups ?? []).map((g) => ({
        key: String(g[groupBy]),
        label: String(g[groupBy]),
        point: g.m_per_intervention,
        low: g.ci95_low_m,
        high: g.ci95_high_m,
        ...g,
      })),
    [report],
  );
  const label = GROUPINGS.find(([k]) => k === groupBy)?.[1] ?? groupBy;
  const total = groups.reduce(
    (a, g) => ({ d: a.d + g.distance_m, n: a.n + g.interventions, runs: a.runs + g.runs }),
    { d: 0, n: 0, runs: 0 },
  );

  return html`<main class="page dashboard">
    <h1>Interventions</h1>
    <form class="filters" onSubmit=${(e) => e.preventDefault()}>
      <div>
        <label for="group-by">Group by</label>
        <select id="group-by" data-testid="group-by" value=${groupBy}
          onChange=${(e) => setQuery({ group_by: e.currentTarget.value, group: null, run: null })}>
          ${GROUPINGS.map(([k, l]) => html`<option value=${k}>${l}</option>`)}
        </select>
      </div>
      <div>
        <label for="f-from">From (UTC day)</label>
        <input id="f-from" type="date" value=${query.from ?? ""}
          onChange=${(e) => setQuery({ from: e.currentTarget.value, group: null, run: null })} />
      </div>
      <div>
        <label for="f-to">To (UTC day, inclusive)</label>
        <input id="f-to" type="date" value=${query.to ?? ""}
          onChange=${(e) => setQuery({ to: e.currentTarget.value, group: null, run: null })} />
      </div>
      <div>
        <label for="f-field">Field</label>
        <select id="f-field" data-testid="filter-field" value=${query.field_id ?? ""}
          onChange=${(e) => setQuery({ field_id: e.currentTarget.value, group: null, run: null })}>
          <option value="">every field</option>
          ${[...fields.values()].map((f) => html`<option value=${f.id}>${f.name}</option>`)}
        </select>
      </div>
      <div>
        <label for="f-model">Model</label>
        <select id="f-model" data-testid="filter-model" value=${query.model_version ?? ""}
          onChange=${(e) => setQuery({ model_version: e.currentTarget.value, group: null, run: null })}>
          <option value="">every model</option>
          ${models.map((m) => html`<option value=${m.version}>${m.version}</option>`)}
        </select>
      </div>
    </form>
    ${query.field_id &&
    html`<p><${Link} href=${`/fields/${query.field_id}`}>This field's rows: where the interventions were</${Link}></p>`}
    ${error && html`<p class="notice error">${error}</p>`}
    <section class="panel">
      <div class="fleet-head">
        <h2>Metres per intervention by ${label.toLowerCase()}</h2>
        <span class="muted" data-testid="dashboard-total">
          ${total.runs} runs · ${formatMetres(total.d)} m · ${total.n} interventions
        </span>
      </div>
      ${report === null
        ? html`<p class="muted">Loading…</p>`
        : html`<${ForestPlot} groups=${groups} selected=${selected}
            onSelect=${(g) => setQuery({ group: g.key === selected ? null : g.key, run: null })} />`}
      <p class="muted">Tap a group to list its runs and interventions. The interval is the exact
        (Garwood) 95% Poisson one; with no interventions there is only a lower bound.</p>
      <${DataTable}
        testid="groups-table"
        filename=${`m-per-intervention-by-${groupBy}.csv`}
        rows=${groups}
        rowKey=${(g) => g.key}
        selectedKey=${selected}
        onRowClick=${(g) => setQuery({ group: g.key === selected ? null : g.key, run: null })}
        columns=${[
          { key: "label", label },
          { key: "runs", label: "Runs", numeric: true },
          { key: "distance_m", label: "Distance (m)", numeric: true, format: (g) => m1(g.distance_m) },
          { key: "interventions", label: "Interventions", numeric: true },
          { key: "point", label: "m / intervention", numeric: true, format: (g) => m1(g.point) },
          { key: "low", label: "95% low (m)", numeric: true, format: (g) => m1(g.low) },
          { key: "high", label: "95% high (m)", numeric: true, format: (g) => (g.high === null ? "∞" : m1(g.high)) },
        ]}
      />
    </section>
    ${selected !== null &&
    html`<section class="panel" data-testid="group-runs">
      <div class="fleet-head">
        <h2>${label} ${selected}: runs</h2>
        <button type="button" class="btn small secondary" onClick=${() => setQuery({ group: null, run: null })}>
          Back to all groups</button>
      </div>
      ${runs === null
        ? html`<p class="muted">Loading runs…</p>`
        : html`<${DataTable}
            testid="runs-table"
            filename=${`runs-${groupBy}-${selected}.csv`}
            rows=${runs}
            rowKey=${(r) => r.id}
            selectedKey=${runId}
            onRowClick=${(r) => setQuery({ run: r.id === runId ? null : r.id })}
            initialSort=${{ key: "started_utc", desc: true }}
            columns=${[
              { key: "started_utc", label: "Started (UTC)", format: (r) => when(r.started_utc) },
              { key: "robot", label: "Robot", value: (r) => robots.get(r.robot_id)?.name ?? String(r.robot_id) },
              { key: "field", label: "Field", value: (r) => fields.get(r.field_id)?.name ?? String(r.field_id) },
              { key: "row", label: "Row" },
              { key: "growth_stage", label: "Stage" },
              { key: "model_version", label: "Model", format: (r) => r.model_version ?? "(none)" },
              { key: "distance_m", label: "Distance (m)", numeric: true, format: (r) => m1(r.distance_m) },
              { key: "interventions", label: "Interventions", numeric: true },
              { key: "end_reason", label: "Ended", format: (r) => r.end_reason ?? "running" },
            ]}
          />`}
    </section>`}
    ${runId &&
    html`<${RunDetail} runId=${runId} robots=${robots} fields=${fields}
      onClose=${() => setQuery({ run: null })} />`}
    <section class="panel">
      ${items === null
        ? html`<p class="muted">Loading interventions…</p>`
        : html`<${DataTable}
            testid="interventions-table"
            caption=${(selected !== null ? `Interventions of ${label.toLowerCase()} ${selected}` : "Interventions") +
              (itemsTotal > items.length ? ` (the newest ${items.length} of ${itemsTotal})` : "")}
            filename="interventions.csv"
            rows=${items}
            rowKey=${(r) => r.id}
            initialSort=${{ key: "time_utc", desc: true }}
            columns=${INTERVENTION_COLUMNS(robots)}
          />`}
    </section>
  </main>`;
}
