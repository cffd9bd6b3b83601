// @ts-check
// Fleet: a card per robot (state, field and row, metres done, speed, battery, model and its
// rollout target, link age). Offline robots stay, greyed. A robot asking for help jumps to
// the top with an alert sound and a badge that stays until someone answers. The shell's
// dock is "STOP ALL" here.
// Topics: fleet, runs, help, telemetry (speed), commands (the dock).

import { ApiError, get, getAll } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { beep } from "../lib/sound.js";
import { currentRun, putHelp, robotState, state, useStore } from "../lib/store.js";
import { loadFleet, onCatchUp } from "../lib/stream.js";
import { Age } from "../components/age.js";
import { Link } from "../components/nav.js";

const SPEED_FRESH_MS = 5000; // a telemetry speed older than this is not "now"
const beeped = new Set(); // help requests this tab has sounded for (once each)

/** The open help requests of each robot, and robots that say "help" with none recorded. */
function helpOf(s) {
  /** @type {Map<number, any[]>} */
  const out = new Map();
  for (const h of s.help.values()) {
    if (h.state !== "open") continue;
    out.set(h.robot_id, [...(out.get(h.robot_id) || []), h]);
  }
  for (const r of s.robots.values()) {
    if (r.mode === "help" && !out.has(r.id)) out.set(r.id, []);
  }
  return out;
}

/** Row lengths of the fields robots are on now (GET /fields/{id}/rows), by field id. */
function useRowLengths(fieldIds) {
  const [lengths, setLengths] = useState(/** @type {Record<number, Record<string, number>>} */ ({}));
  const key = [...new Set(fieldIds)].sort().join(",");
  useEffect(() => {
    for (const id of new Set(fieldIds)) {
      if (lengths[id]) continue;
      get(`/fields/${id}/rows`)
        .then((f) => {
          const byRow = {};
          for (const row of f.rows) if (row.length_m) byRow[row.name] = row.length_m;
          setLengths((old) => ({ ...old, [id]: byRow }));
        })
        .catch((err) => {
          if (!(err instanceof ApiError)) throw err; // the card shows metres without a total
        });
    }
  }, [key]);
  return lengths;
}

function fmt(v, digits = 1, unit = "") {
  return v === null || v === undefined ? "—" : `${Number(v).toFixed(digits)}${unit}`;
}

/** @param {{robot: any, help: any[] | undefined, rowLength: number | undefined}} props */
function RobotCard({ robot, help, rowLength }) {
  const run = useStore((s) => currentRun(s, robot));
  const last = useStore((s) => {
    const samples = s.telemetry.get(robot.id);
    return samples && samples.length ? samples[samples.length - 1] : null;
  });
  const word = help ? "help" : robotState(robot);
  const offline = word === "offline" || !robot.connected;
  const speedFresh = last && Date.now() - Date.parse(last.time_utc) < SPEED_FRESH_MS;
  const done = robot.distance_along_row_m;
  const pct = rowLength && done !== null && done !== undefined ? Math.min(100, (100 * done) / rowLength) : null;
  const cls = ["card", word, offline ? "offline" : ""].join(" ");
  return html`<${Link}
    href=${`/robots/${robot.id}`}
    class=${cls}
    data-testid="robot-card"
    data-robot=${robot.id}
    data-state=${word}
  >
    <div class="top">
      <span class="name">${robot.name}</span>
      <span class=${"state " + word} data-testid="robot-state">${word}</span>
    </div>
    ${help &&
    html`<div class="help-alert" role="alert" data-testid="help-badge">
      ASKING FOR HELP${help.length ? `: ${help[0].reason}` : ""}
      ${help.length > 0 && html` <${Age} utc=${help[0].asked_utc} always />`}
    </div>`}
    <dl>
      <dt>Field</dt>
      <dd data-testid="robot-run">
        ${run?.row
          ? html`${run.field_name ?? `field ${run.field_id}`} · row ${run.row}${robot.run_id ? "" : " (starting…)"}`
          : run
            ? "a run"
            : "—"}
      </dd>
      <dt>Done</dt>
      <dd data-testid="robot-distance">
        ${run && done !== null && done !== undefined
          ? html`${fmt(done)} m${rowLength ? html` of ${fmt(rowLength, 0)} m` : ""}`
          : "—"}
        ${pct !== null && run && html`<div class="progress"><span style=${{ width: pct + "%" }}></span></div>`}
      </dd>
      <dt>Speed</dt>
      <dd>
        ${speedFresh ? fmt(last.speed_mps, 2, " m/s") : "—"}
        ${run && html` <span class="muted">(set ${fmt(run.speed_mps, 1)})</span>`}
      </dd>
      <dt>Battery</dt>
      <dd>${fmt(robot.battery_pct, 0, " %")}</dd>
      <dt>Model</dt>
      <dd>
        ${robot.model_version ?? "—"}
        ${robot.target_model_version &&
        robot.target_model_version !== robot.model_version &&
        html` → <span data-testid="robot-target">${robot.target_model_version}</span>`}
        ${robot.model_healthy === false && html` <span class="bad">(faulted)</span>`}
      </dd>
      <dt>Link</dt>
      <dd>
        ${robot.connected ? "online" : robot.link === "offline" ? "offline" : "link down"}${" · "}
        <${Age} ms=${robot.heard_ms} prefix="last heard " always never="never heard" />
      </dd>
    </dl>
  </${Link}>`;
}

export default function Fleet() {
  const robots = useStore((s) => [...s.robots.values()]);
  const help = useStore(helpOf);
  const [error, setError] = useState("");
  const [loaded, setLoaded] = useState(state.robots.size > 0);

  useEffect(() => {
    const load = () =>
      Promise.all([
        loadFleet().then(() => setLoaded(true)),
        getAll("/help-requests", { state: "open" }).then((items) => items.forEach(putHelp)),
      ])
        .then(() => setError(""))
        .catch((err) => setError(err instanceof Error ? err.message : String(err)));
    load();
    return onCatchUp(load);
  }, []);

  // a new request for help: sound once (the badge stays until it is answered)
  const openIds = [...help.values()].flat().map((h) => h.id);
  useEffect(() => {
    const fresh = openIds.filter((id) => !beeped.has(id));
    fresh.forEach((id) => beeped.add(id));
    if (fresh.length) beep();
  }, [openIds.join(",")]);

  const fieldIds = robots.map((r) => currentRun(state, r)?.field_id).filter(Boolean);
  const lengths = useRowLengths(fieldIds);
  // asking for help first, offline last (greyed, never hidden), by name within each
  const rank = (r) => (help.has(r.id) ? 0 : r.connected ? 1 : 2);
  const sorted = [...robots].sort(
    (a, b) => rank(a) - rank(b) || a.name.localeCompare(b.name, undefined, { numeric: true }),
  );
  const online = robots.filter((r) => r.connected).length;

  return html`<main class="page">
    <div class="fleet-head">
      <h1>Fleet</h1>
      <span class="muted" data-testid="fleet-summary">
        ${robots.length} robots · ${online} online${help.size ? ` · ${help.size} asking for help` : ""}
      </span>
      <${Link} href="/start" class="btn primary">Start a row</${Link}>
    </div>
    ${error && html`<p class="notice error" role="alert">${error}</p>`}
    ${!loaded && !error && html`<p class="muted">Loading the fleet…</p>`}
    ${loaded && robots.length === 0 && html`<p>No robots are registered yet (an admin adds them).</p>`}
    <div class="cards">
      ${sorted.map((r) => {
        const run = currentRun(state, r);
        return html`<${RobotCard}
          key=${r.id}
          robot=${r}
          help=${help.get(r.id)}
          rowLength=${run ? lengths[run.field_id]?.[run.row] : undefined}
        />`;
      })}
    </div>
  </main>`;
}
