// @ts-check
// Models and rollouts (admins act; everyone else sees it all read-only, the controls
// disabled with the reason): the registry, upload of a package (the server's refusal shown
// verbatim), the stable / canary aliases and their history, metres per intervention of each
// model version side by side, and staged rollouts watched live with pause / resume / abort
// / rollback: each robot's row shows its model updater's state from the stream (a download's
// progress in %, a failure's or a rollback's reason verbatim, that row in red).

import { API_BASE, ApiError, can, describeError, get, getAll, post, request, session, toLogin } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { putRollout, state, useStore } from "../lib/store.js";
import { onCatchUp } from "../lib/stream.js";
import { ConfirmButton } from "../components/confirm-button.js";
import { ForestPlot } from "../components/forest.js";
import { GatedButton, roleReason } from "../components/gated.js";
import { DataTable } from "../components/table.js";

const ALIASES = ["stable", "canary"];
// app/services/rollouts.py ACTIONS: the states each action applies to
export const ROLLOUT_ACTIONS = {
  pause: ["running"],
  resume: ["paused", "halted"],
  abort: ["running", "paused", "halted"],
  rollback: ["running", "paused", "halted", "completed", "aborted"],
};
const MAX_STAGES = 3; // stages offered in the form: canary, then up to two groups

// The updater's states that end a deploy badly (cropfollow.messages.UpdateState): the row
// stands out and its reason is shown as the robot wrote it.
const BAD_UPDATES = ["failed", "rolled_back"];

/**
 * What a robot's updater is doing, in words: "downloading 40 %", "rolled back: <reason>",
 * "shadow: 212 of 500 frames" (the robot's detail after the state, verbatim).
 * @param {{state: string, detail: string, bytes_done: number | null, bytes_total: number | null} | null} u
 */
export function updateText(u) {
  if (!u) return "—";
  const words = u.state.replace(/_/g, " ");
  const pct = downloadPct(u);
  if (pct !== null) return `${words} ${pct} %`;
  // the robot's own words: why it failed, rolled back or was cancelled, or how far a check is
  return u.detail ? `${words}: ${u.detail}` : words;
}

/** A download's progress in whole per cent, or null when not downloading or size unknown. */
export function downloadPct(u) {
  if (!u || u.state !== "downloading" || u.bytes_done == null || !u.bytes_total) return null;
  return Math.min(100, Math.floor((100 * u.bytes_done) / u.bytes_total));
}

function UpdaterCell({ update }) {
  if (!update) return html`<span class="muted">not reported</span>`;
  const pct = downloadPct(update);
  if (BAD_UPDATES.includes(update.state)) {
    // wide enough to read the reason in a few lines, even on a phone (the table scrolls)
    return html`<p class="help-alert" data-testid="update-bad" style=${{ minWidth: "12rem" }}>${updateText(update)}</p>`;
  }
  return html`<div data-testid="update-state"><strong>${updateText(update)}</strong>
    ${pct !== null && html`<div class="progress" role="progressbar" aria-valuenow=${pct}
      aria-valuemin="0" aria-valuemax="100"><span style=${{ width: pct + "%" }}></span></div>`}</div>`;
}

/** The rollout's robots, one row each, in stage order; a failed or rolled-back one in red.
 * The updater's state comes next to the name, so a phone shows both before it scrolls. */
function RolloutRobots({ robots }) {
  const linkOf = (x) => {
    const robot = state.robots.get(x.robot_id);
    const link = robot ? (robot.connected ? "online" : robot.link) : x.link;
    return link + (["deploying", "rolling_back"].includes(x.state) && link !== "online" ? " (waits)" : "");
  };
  return html`<div class="table-scroll data-table"><table data-testid="rollout-robots">
    <thead><tr>
      <th>Robot</th><th>Updater</th><th>State</th><th class="num">Stage</th><th>Link</th>
      <th>Before</th><th>Detail</th>
    </tr></thead>
    <tbody>
      ${robots.map((x) => {
        const bad = !!x.update && BAD_UPDATES.includes(x.update.state);
        return html`<tr key=${x.robot_id} data-testid=${`rollout-robot-${x.name}`}
          data-update=${x.update?.state ?? ""}
          style=${bad ? { background: "var(--red-bg)", outline: "4px solid var(--red)", outlineOffset: "-4px" } : {}}>
          <td><strong>${x.name}</strong></td>
          <td><${UpdaterCell} update=${x.update} /></td>
          <td>${x.state.replace(/_/g, " ")}</td>
          <td class="num">${x.stage + 1}</td>
          <td>${linkOf(x)}</td>
          <td>${x.previous_version ?? "—"}</td>
          <td>${x.update && x.detail === updateText(x.update) ? "" : x.detail}</td>
        </tr>`;
      })}
    </tbody>
  </table></div>`;
}

const when = (utc) => (utc ? utc.slice(0, 16).replace("T", " ") : "");
const size = (n) => (n >= 1e6 ? `${(n / 1e6).toFixed(2)} MB` : `${Math.max(1, Math.round(n / 1e3))} kB`);

/** The manifest's headline metrics: top-level numbers and strings, "name: value". */
export function metricText(metrics) {
  return Object.entries(metrics || {})
    .filter(([, v]) => typeof v === "number" || typeof v === "string")
    .map(([k, v]) => `${k}: ${typeof v === "number" ? +v.toFixed(3) : v}`)
    .join(", ");
}

/** POST a package file as the request body (the API client sends JSON or forms only). */
async function uploadPackage(file) {
  const s = session();
  if (!s) {
    toLogin("Please log in.");
    throw new ApiError("please log in", 401);
  }
  let response;
  try {
    response = await fetch(`${API_BASE}/models`, {
      method: "POST",
      headers: { Authorization: `Bearer ${s.token}`, "Content-Type": "application/octet-stream" },
      body: file,
    });
  } catch {
    throw new ApiError(describeError(0, null), 0);
  }
  const text = await response.text();
  let data = null;
  try {
    data = text ? JSON.parse(text) : null;
  } catch {
    data = text;
  }
  if (response.status === 401) toLogin("Your session has ended: log in again.");
  if (!response.ok) throw new ApiError(describeError(response.status, data), response.status, data);
  return data;
}

function Upload({ onDone }) {
  const [file, setFile] = useState(/** @type {File | null} */ (null));
  const [busy, setBusy] = useState(false);
  const [result, setResult] = useState(/** @type {{ok: boolean, text: string} | null} */ (null));
  const reason = roleReason("admin", "upload models");
  return html`<fieldset>
    <legend>Upload a package</legend>
    <input type="file" accept=".cfpkg,application/octet-stream" data-testid="upload-file"
      disabled=${!!reason} title=${reason}
      onChange=${(e) => {
        setFile(e.currentTarget.files?.[0] ?? null);
        setResult(null);
      }} />
    <div class="buttons">
      <${GatedButton} role="admin" what="upload models" testid="upload" busy=${busy}
        disabled=${!file}
        onClick=${async () => {
          setBusy(true);
          setResult(null);
          try {
            const m = await uploadPackage(file);
            setResult({ ok: true, text: m.created ? `Uploaded ${m.version}.` : `${m.version} was already stored (the same bytes).` });
            onDone();
          } catch (err) {
            setResult({ ok: false, text: err instanceof Error ? err.message : String(err) });
          } finally {
            setBusy(false);
          }
        }}>${busy ? "Uploading…" : "Upload"}</${GatedButton}>
    </div>
    ${result &&
    (result.ok
      ? html`<p class="ok" data-testid="upload-ok">${result.text}</p>`
      : html`<div class="notice error" data-testid="upload-refusal"><strong>Refused:</strong>
          <pre class="verbatim">${result.text}</pre></div>`)}
  </fieldset>`;
}

function Aliases({ aliases, models, onMoved }) {
  const [history, setHistory] = useState(/** @type {Record<string, any[]>} */ ({}));
  const [pick, setPick] = useState(/** @type {Record<string, string>} */ ({}));
  const [error, setError] = useState("");
  const load = () =>
    Promise.all(ALIASES.map((a) => get(`/aliases/${a}/history`, { limit: 10 }).then((p) => [a, p.items])))
      .then((pairs) => setHistory(Object.fromEntries(pairs)))
      .catch((e) => setError(e.message));
  useEffect(() => {
    load();
  }, [aliases]);
  const reason = roleReason("admin", "move aliases");
  return html`<div class="alias-grid">
    ${error && html`<p class="notice error">${error}</p>`}
    ${ALIASES.map((a) => {
      const now = aliases.find((x) => x.alias === a);
      return html`<div class="panel" data-testid=${`alias-${a}`}>
        <h3>${a}: <span data-testid="alias-version">${now ? now.version : "not set"}</span></h3>
        <div class="buttons">
          <select aria-label=${`new version for ${a}`} disabled=${!!reason} title=${reason}
            value=${pick[a] ?? ""} onChange=${(e) => setPick({ ...pick, [a]: e.currentTarget.value })}>
            <option value="">choose a version</option>
            ${models.map((m) => html`<option value=${m.version}>${m.version}</option>`)}
          </select>
          <${GatedButton} role="admin" what="move aliases" disabled=${!pick[a]}
            onClick=${() =>
              request("PUT", `/aliases/${a}`, { json: { version: pick[a] } })
                .then(() => {
                  setError("");
                  onMoved();
                })
                .catch((e) => setError(e.message))}>Point ${a} here</${GatedButton}>
        </div>
        <ol class="history">
          ${(history[a] ?? []).map(
            (h) => html`<li>${when(h.moved_utc)}: ${h.previous ?? "—"} → <strong>${h.version}</strong>
              <span class="muted"> by ${h.moved_by}</span></li>`,
          )}
        </ol>
      </div>`;
    })}
  </div>`;
}

function NewRollout({ models, onCreated }) {
  useStore((s) => s.robots.size);
  const robots = [...state.robots.values()].filter((r) => !r.disabled);
  const [version, setVersion] = useState("");
  const [stageOf, setStageOf] = useState(/** @type {Record<number, number>} */ ({}));
  const [maxFailures, setMaxFailures] = useState(0);
  const [error, setError] = useState("");
  const [busy, setBusy] = useState(false);
  const reason = roleReason("admin", "start rollouts");
  const stages = [];
  for (let s = 1; s <= MAX_STAGES; s++) {
    const ids = robots.filter((r) => stageOf[r.id] === s).map((r) => r.id);
    if (ids.length) stages.push(ids);
  }
  return html`<fieldset data-testid="new-rollout">
    <legend>Start a rollout</legend>
    <label for="ro-version">Version</label>
    <select id="ro-version" data-testid="rollout-version" value=${version} disabled=${!!reason}
      onChange=${(e) => setVersion(e.currentTarget.value)}>
      <option value="">choose a version</option>
      ${models.map((m) => html`<option value=${m.version}>${m.version}</option>`)}
    </select>
    <label>Robots by stage (stage 1 is the canary; later stages go once it has installed)</label>
    <div class="table-scroll"><table class="stage-table">
      <thead><tr><th>Robot</th><th>Model now</th>${[0, 1, 2, 3].map((s) => html`<th>${s === 0 ? "not in it" : `stage ${s}`}</th>`)}</tr></thead>
      <tbody>
        ${robots.map(
          (r) => html`<tr>
            <td>${r.name}</td><td>${r.model_version ?? "—"}</td>
            ${[0, 1, 2, 3].map(
              (s) => html`<td><label class="choice ${(stageOf[r.id] ?? 0) === s ? "selected" : ""}">
                <input type="radio" name=${`stage-${r.id}`} data-testid=${`stage-${r.name}-${s}`}
                  checked=${(stageOf[r.id] ?? 0) === s} disabled=${!!reason}
                  onChange=${() => setStageOf({ ...stageOf, [r.id]: s })} />${s === 0 ? "—" : s}
              </label></td>`,
            )}
          </tr>`,
        )}
      </tbody>
    </table></div>
    <label for="ro-fail">Failures tolerated before it halts</label>
    <input id="ro-fail" type="number" min="0" step="1" value=${maxFailures} disabled=${!!reason}
      onInput=${(e) => setMaxFailures(Math.max(0, Number(e.currentTarget.value) || 0))} />
    ${error && html`<p class="notice error" data-testid="rollout-error">${error}</p>`}
    <div class="buttons">
      <${GatedButton} role="admin" what="start rollouts" testid="rollout-start" busy=${busy}
        disabled=${!version || stages.length === 0}
        onClick=${async () => {
          setBusy(true);
          setError("");
          try {
            const r = await post("/rollouts", { version, stages, max_failures: maxFailures });
            putRollout(r);
            onCreated(r.id);
          } catch (e) {
            setError(e.message);
          } finally {
            setBusy(false);
          }
        }}>Start rollout</${GatedButton}>
    </div>
  </fieldset>`;
}

function RolloutView({ id }) {
  const [rest, setRest] = useState(/** @type {any} */ (null));
  const [error, setError] = useState("");
  const live = useStore((s) => s.rollouts.get(id));
  // robots' links change the waiting marks
  useStore((s) => [...s.robots.values()].map((r) => `${r.id}:${r.connected}:${r.link}`).join("|"));
  const load = () =>
    get(`/rollouts/${id}`)
      .then((r) => {
        setRest(r);
        setError("");
      })
      .catch((e) => setError(e.message));
  useEffect(() => {
    load();
    return onCatchUp(load);
  }, [id]);
  useEffect(() => {
    if (live && rest && live.updated_utc > rest.updated_utc) load(); // the stream said it moved
  }, [live?.updated_utc]);
  // the stream's rollout when at least as new as REST's (an updater's reports come this way)
  const r = live && rest && live.updated_utc >= rest.updated_utc ? { ...rest, ...live, robots: live.robots } : rest;
  if (!r) return error ? html`<p class="notice error">${error}</p>` : html`<p class="muted">Loading…</p>`;
  const act = (action) =>
    post(`/rollouts/${id}/${action}`)
      .then((x) => {
        putRollout(x);
        load();
      })
      .catch((e) => setError(`${action}: ${e.message}`));
  const allowed = (a) => ROLLOUT_ACTIONS[a].includes(r.state);
  const adminReason = roleReason("admin", "control rollouts");
  return html`<section class="panel" data-testid="rollout" data-state=${r.state}>
    <div class="fleet-head">
      <h3>Rollout ${r.id}: ${r.version}</h3>
      <span class=${`state rollout-${r.state}`} data-testid="rollout-state">${r.state.replace("_", " ")}</span>
    </div>
    <p class="muted">${[
      // past the last stage once completed: "stage 2 of 1" would read as an error
      r.stage >= r.stages ? `all ${r.stages} stage(s) done` : `stage ${r.stage + 1} of ${r.stages}`,
      `tolerates ${r.max_failures} failures`,
      r.detail,
      `by ${r.created_by} ${when(r.created_utc)}`,
    ].filter(Boolean).join(" · ")}</p>
    ${error && html`<p class="notice error" data-testid="rollout-action-error">${error}</p>`}
    <div class="buttons">
      <${GatedButton} role="admin" what="control rollouts" testid="rollout-pause"
        disabled=${!allowed("pause")} onClick=${() => act("pause")}>Pause</${GatedButton}>
      <${GatedButton} role="admin" what="control rollouts" testid="rollout-resume"
        disabled=${!allowed("resume")} onClick=${() => act("resume")}>Resume</${GatedButton}>
      <span data-testid="rollout-abort"><${ConfirmButton} disabled=${!!adminReason || !allowed("abort")}
        reason=${adminReason} confirmText="Tap again to abort" onConfirm=${() => act("abort")}>Abort</${ConfirmButton}></span>
      <span data-testid="rollout-rollback"><${ConfirmButton} disabled=${!!adminReason || !allowed("rollback")}
        reason=${adminReason} confirmText="Tap again to roll back"
        onConfirm=${() => act("rollback")}>Roll back</${ConfirmButton}></span>
    </div>
    <${RolloutRobots} robots=${r.robots} />
  </section>`;
}

export default function Models({ query }) {
  const [models, setModels] = useState(/** @type {any[]} */ ([]));
  const [aliases, setAliases] = useState(/** @type {any[]} */ ([]));
  const [metrics, setMetrics] = useState(/** @type {any[]} */ ([]));
  const [rollouts, setRollouts] = useState(/** @type {any[]} */ ([]));
  const [error, setError] = useState("");
  const [reloads, setReloads] = useState(0);
  const streamed = useStore((s) => s.rollouts.size); // a new rollout: reload the list
  useStore((s) => [...s.rollouts.values()].map((r) => `${r.id}:${r.state}`).join("|")); // chips
  const selected = query.rollout ? Number(query.rollout) : rollouts[0]?.id ?? null;
  const reload = () => setReloads((n) => n + 1);
  useEffect(() => {
    Promise.all([
      getAll("/models"),
      get("/aliases"),
      get("/metrics/m-per-intervention", { group_by: "model_version" }),
      get("/rollouts", { limit: 20 }),
    ])
      .then(([ms, as, mpi, ros]) => {
        setModels(ms);
        setAliases(as);
        setMetrics(mpi.groups);
        setRollouts(ros.items);
        setError("");
      })
      .catch((e) => setError(e.message));
  }, [reloads, streamed]);
  useEffect(() => onCatchUp(reload), []);
  const pickRollout = (id) => {
    history.replaceState(null, "", `/models?rollout=${id}`);
    dispatchEvent(new PopStateEvent("popstate"));
  };
  return html`<main class="page models-page">
    <h1>Models and rollouts</h1>
    ${!can("admin") && html`<p class="notice">Read-only: only admins can upload models, move aliases and run rollouts.</p>`}
    ${error && html`<p class="notice error">${error}</p>`}
    <section class="panel">
      <h2>Registry</h2>
      <${DataTable}
        testid="models-table"
        filename="models.csv"
        rows=${models}
        rowKey=${(m) => m.version}
        initialSort=${{ key: "uploaded_utc", desc: true }}
        columns=${[
          { key: "version", label: "Version" },
          { key: "variant", label: "Variant", value: (m) => `${m.manifest.variant ?? ""} ${m.manifest.precision ?? ""}`.trim()
              // a second network that answers where the first sees one row (docs/perception.md)
              + (m.manifest.one_row_network ? " + one-row network" : "") },
          { key: "input", label: "Input", value: (m) => (m.manifest.input ? `${m.manifest.input.width}×${m.manifest.input.height}` : "") },
          { key: "signer", label: "Signer key", value: (m) => m.manifest.signer ?? "" },
          { key: "metrics", label: "Metrics (manifest)", value: (m) => metricText(m.metrics) },
          { key: "bytes", label: "Size", numeric: true, format: (m) => size(m.bytes) },
          { key: "uploaded_utc", label: "Uploaded (UTC)", format: (m) => `${when(m.uploaded_utc)} by ${m.uploaded_by}` },
        ]}
      />
      <${Upload} onDone=${reload} />
    </section>
    <section class="panel">
      <h2>Aliases</h2>
      <${Aliases} aliases=${aliases} models=${models} onMoved=${reload} />
    </section>
    <section class="panel">
      <h2>Metres per intervention by model version</h2>
      <${ForestPlot} groups=${metrics.map((g) => ({
        key: g.model_version, label: g.model_version, point: g.m_per_intervention,
        low: g.ci95_low_m, high: g.ci95_high_m }))} />
    </section>
    <section class="panel">
      <h2>Rollouts</h2>
      ${rollouts.length > 0 &&
      html`<div class="choices" data-testid="rollout-list">
        ${rollouts.map(
          (r) => html`<button type="button" class=${"choice" + (r.id === selected ? " selected" : "")}
            onClick=${() => pickRollout(r.id)}>#${r.id} ${r.version} · ${(state.rollouts.get(r.id) ?? r).state}</button>`,
        )}
      </div>`}
      ${selected !== null && html`<${RolloutView} key=${selected} id=${selected} />`}
      <${NewRollout} models=${models} onCreated=${(id) => {
        pickRollout(id);
        reload();
      }} />
    </section>
  </main>`;
}
