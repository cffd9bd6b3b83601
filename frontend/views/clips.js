// @ts-check
// Clips: what robots kept around their interventions, help requests, e-stops and triggers
// (docs/flywheel.md), newest first, filtered by robot, run, trigger, model version,
// labelled or not, reason and intervention. The filters live in the URL (the dashboard's
// interventions and the robot screen link here with theirs). A stored clip opens on the
// labelling screen (/clips/<sha256>); one still on the robot can be asked for.
// REST only: GET /clips, GET /models (the versions), POST /clips/{sha256}/request.

import { get, getAll, post } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { navigate } from "../lib/router.js";
import { state, useStore } from "../lib/store.js";
import { loadFleet, onCatchUp } from "../lib/stream.js";
import { GatedButton } from "../components/gated.js";
import { DataTable } from "../components/table.js";

const LIST_MAX = 200; // clips listed at most (the newest); the API pages at 200
// app/schemas/clips.py ClipTrigger, as a person reads it
export const TRIGGER_TEXT = {
  intervention: "intervention",
  help_request: "help request",
  estop: "e-stop",
  capture: "captured by a person",
  high_sigma: "high σ",
  shadow_disagreement: "shadow model disagreed",
};
// app/schemas/clips.py ClipReason, in the order the clip screen shows them (keys 1–8)
export const REASONS = [
  ["weeds_occlusion", "Weeds / occlusion"],
  ["gap", "Gap in the row"],
  ["canopy_closure", "Canopy closure"],
  ["lodging", "Lodging"],
  ["end_of_row", "End of row"],
  ["obstacle", "Obstacle"],
  ["wrong_row", "Wrong row"],
  ["false_alarm", "False alarm"],
];
export const REASON_TEXT = Object.fromEntries(REASONS);
const when = (utc) => (utc ? utc.slice(0, 16).replace("T", " ") : "");
const m1 = (v) => (typeof v === "number" ? v.toFixed(1) : "");

/** The page's query as the API's filters (unknown keys are left out). */
export function clipFilters(q) {
  const f = {};
  for (const k of ["robot_id", "run_id", "trigger", "model_version", "labelled", "reason", "intervention_id"]) {
    if (q[k]) f[k] = q[k];
  }
  return f;
}

function RequestButton({ clip, onDone }) {
  const [error, setError] = useState("");
  const [busy, setBusy] = useState(false);
  if (clip.requested) return html`<span class="muted">asked for by ${clip.requested_by}</span>`;
  return html`<span>
    <${GatedButton} role="agronomist" what="ask robots for clips" quiet class="small secondary" busy=${busy}
      testid="request-clip"
      onClick=${async (e) => {
        e?.stopPropagation?.();
        setBusy(true);
        setError("");
        try {
          onDone(await post(`/clips/${clip.sha256}/request`));
        } catch (err) {
          setError(`not sent: ${err.message}`);
        } finally {
          setBusy(false);
        }
      }}>Ask the robot for it</${GatedButton}>
    ${error && html` <span class="error">${error}</span>`}
  </span>`;
}

export default function Clips({ query }) {
  const filters = clipFilters(query);
  const key = JSON.stringify(filters);
  useStore((s) => s.robots.size); // robot names appear once the fleet has loaded
  const robots = state.robots;
  const [items, setItems] = useState(/** @type {any[] | null} */ (null));
  const [total, setTotal] = useState(0);
  const [models, setModels] = useState(/** @type {string[]} */ ([]));
  const [error, setError] = useState("");
  const [reloads, setReloads] = useState(0);
  const [runText, setRunText] = useState(query.run_id ?? "");
  const [modelText, setModelText] = useState(query.model_version ?? "");

  const setQuery = (changes) => {
    const next = { ...query, ...changes };
    for (const k of Object.keys(next)) if (next[k] === "" || next[k] === null) delete next[k];
    const qs = new URLSearchParams(next).toString();
    navigate("/clips" + (qs ? "?" + qs : ""), true);
  };

  useEffect(() => {
    loadFleet().catch((e) => setError(e.message));
    getAll("/models")
      .then((ms) => setModels(ms.map((m) => m.version)))
      .catch(() => setModels([])); // the filter still takes any version typed
    return onCatchUp(() => setReloads((n) => n + 1));
  }, []);

  useEffect(() => {
    let live = true;
    setError("");
    get("/clips", { ...filters, limit: LIST_MAX })
      .then((p) => {
        if (!live) return;
        setItems(p.items);
        setTotal(p.total);
      })
      .catch((e) => live && setError(e.message));
    return () => {
      live = false;
    };
  }, [key, reloads]);

  const robotName = (id) => robots.get(id)?.name ?? `robot ${id}`;
  const replace = (c) => setItems((list) => (list ?? []).map((x) => (x.sha256 === c.sha256 ? c : x)));
  const filtered = Object.keys(filters).length > 0;
  return html`<main class="page clips-page">
    <h1>Clips</h1>
    <p class="muted">What the robots kept around their interventions, help requests, e-stops and
      triggers: about 10 s before and 5 s after. Open a clip to watch it with its telemetry, say why
      the robot needed help, and label its frames by dragging the row lines.</p>
    <form class="filters" onSubmit=${(e) => {
      e.preventDefault();
      setQuery({ run_id: runText.trim(), model_version: modelText.trim() });
    }}>
      <div>
        <label for="c-robot">Robot</label>
        <select id="c-robot" data-testid="filter-robot" value=${query.robot_id ?? ""}
          onChange=${(e) => setQuery({ robot_id: e.currentTarget.value })}>
          <option value="">every robot</option>
          ${[...robots.values()].map((r) => html`<option value=${r.id}>${r.name}</option>`)}
        </select>
      </div>
      <div>
        <label for="c-trigger">Trigger</label>
        <select id="c-trigger" data-testid="filter-trigger" value=${query.trigger ?? ""}
          onChange=${(e) => setQuery({ trigger: e.currentTarget.value })}>
          <option value="">every trigger</option>
          ${Object.entries(TRIGGER_TEXT).map(([k, t]) => html`<option value=${k}>${t}</option>`)}
        </select>
      </div>
      <div>
        <label for="c-labelled">Labelled</label>
        <select id="c-labelled" data-testid="filter-labelled" value=${query.labelled ?? ""}
          onChange=${(e) => setQuery({ labelled: e.currentTarget.value })}>
          <option value="">labelled or not</option>
          <option value="false">no frame labelled yet</option>
          <option value="true">with labelled frames</option>
        </select>
      </div>
      <div>
        <label for="c-reason">Reason</label>
        <select id="c-reason" data-testid="filter-reason" value=${query.reason ?? ""}
          onChange=${(e) => setQuery({ reason: e.currentTarget.value })}>
          <option value="">any reason</option>
          ${REASONS.map(([k, t]) => html`<option value=${k}>${t}</option>`)}
        </select>
      </div>
      <div>
        <label for="c-model">Model version</label>
        <input id="c-model" data-testid="filter-model" list="c-models" value=${modelText}
          placeholder="every model" onInput=${(e) => setModelText(e.currentTarget.value)}
          onChange=${(e) => setQuery({ model_version: e.currentTarget.value.trim() })} />
        <datalist id="c-models">${models.map((v) => html`<option value=${v} />`)}</datalist>
      </div>
      <div>
        <label for="c-run">Run</label>
        <input id="c-run" data-testid="filter-run" value=${runText} placeholder="every run"
          onInput=${(e) => setRunText(e.currentTarget.value)}
          onChange=${(e) => setQuery({ run_id: e.currentTarget.value.trim() })} />
      </div>
    </form>
    ${query.intervention_id &&
    html`<p class="notice" data-testid="intervention-filter">The clips of intervention ${query.intervention_id}.
      <button type="button" class="btn small secondary" onClick=${() => setQuery({ intervention_id: null })}>Show every clip</button></p>`}
    ${error && html`<p class="notice error">${error}</p>`}
    <section class="panel">
      ${items === null
        ? html`<p class="muted">Loading clips…</p>`
        : html`<${DataTable}
            testid="clips-table"
            caption=${(filtered ? "Clips that match" : "Clips") + (total > items.length ? ` (the newest ${items.length} of ${total})` : "")}
            filename="clips.csv"
            empty=${filtered ? "No clip matches these filters." : "No clips yet: robots keep one at each intervention."}
            rows=${items}
            rowKey=${(c) => c.sha256}
            onRowClick=${(c) => c.state === "stored" && navigate(`/clips/${c.sha256}`)}
            initialSort=${{ key: "created_utc", desc: true }}
            columns=${[
              { key: "created_utc", label: "When (UTC)", format: (c) => when(c.created_utc) },
              { key: "robot", label: "Robot", value: (c) => robotName(c.robot_id) },
              {
                key: "trigger",
                label: "Trigger",
                format: (c) =>
                  (TRIGGER_TEXT[c.trigger] ?? c.trigger) + (c.intervention_cause ? ` (${c.intervention_cause.replace(/_/g, " ")})` : ""),
              },
              { key: "where", label: "Row, at", value: (c) => (c.row ? `row ${c.row}${c.distance_m !== null ? `, ${m1(c.distance_m)} m` : ""}` : "") },
              { key: "model_version", label: "Model", format: (c) => c.model_version ?? "(none)" },
              { key: "frame_count", label: "Frames", numeric: true, format: (c) => (c.frame_count === null ? "" : String(c.frame_count)) },
              { key: "labelled_frames", label: "Labelled", numeric: true },
              { key: "reason", label: "Reason", format: (c) => (c.reason ? REASON_TEXT[c.reason] ?? c.reason : "") },
              {
                key: "state",
                label: "",
                format: (c) => (c.state === "stored" ? "open ›" : `on the robot: ${Math.floor((100 * c.bytes_received) / Math.max(1, c.bytes))} % sent`),
                render: (c) =>
                  c.state === "stored"
                    ? html`<strong>Open ›</strong>`
                    : html`<span class="muted">on the robot (${Math.floor((100 * c.bytes_received) / Math.max(1, c.bytes))} % sent)</span>
                        <${RequestButton} clip=${c} onDone=${replace} />`,
              },
            ]}
          />`}
    </section>
  </main>`;
}
