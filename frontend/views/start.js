// @ts-check
// Start a row (agronomists): field → row (on the field's schematic or from a list) → robot
// (only idle, online, not e-stopped ones are offered; the others are shown with the reason)
// → speed and growth stage → a pre-flight summary → Start (POST /robots/{id}/runs). The run
// then shows on the robot's card at once (the answer goes into the store before the stream
// says so). Query: ?robot=<id>&field=<id>&row=<name> preselect.
// Topics: fleet (who may be offered, live), runs, commands.

import { ApiError, get, getAll, post } from "../lib/api.js";
import { html, useEffect, useState } from "../lib/preact.js";
import { navigate } from "../lib/router.js";
import { putCommand, putField, putRun, robotState, useStore } from "../lib/store.js";
import { loadFleet, onCatchUp } from "../lib/stream.js";
import { Age } from "../components/age.js";
import { GatedButton } from "../components/gated.js";
import { FieldSchematic } from "../components/schematic.js";

// cropfollow/messages.py RunSpec: 0 < speed_mps ≤ 2.0; these are the choices offered
const SPEEDS_MPS = [0.4, 0.6, 0.8, 1.0, 1.2];
const DEFAULT_SPEED_MPS = 0.8;
const GROWTH_STAGES = [
  ["early", "Early season (short crop, straight rows visible)"],
  ["late", "Late season (canopy closed)"],
];
const LOW_BATTERY_PCT = 25; // below this a row of a few hundred metres may not be finished
const LINK_FRESH_MS = 10000; // app/config.py stale_after_s: heard within this is online

/** Why a robot cannot take a run now ("" when it can). */
export function notOffered(robot) {
  if (robot.disabled) return "disabled by an administrator";
  if (!robot.connected) return robot.link === "offline" ? "offline" : "its link is down";
  if (robot.estop) return "e-stopped: reset its e-stop first";
  const word = robotState(robot);
  if (robot.run_id || robot.run) return `on a run (${word}): stop it first`;
  if (word === "updating") return "installing a model update";
  if (word !== "idle") return `not idle (${word})`;
  return "";
}

function Step({ n, title, done, children }) {
  return html`<fieldset data-testid=${"step-" + n}>
    <legend>${n}. ${title} ${done ? html`<span class="ok">✓</span>` : ""}</legend>
    ${children}
  </fieldset>`;
}

/** @param {{label: any, selected: boolean, onPick: () => void, unavailable?: string, testid?: string}} p */
function Choice({ label, selected, onPick, unavailable, testid }) {
  return html`<label
    class=${"choice" + (selected ? " selected" : "") + (unavailable ? " unavailable" : "")}
    data-testid=${testid}
  >
    <input type="radio" checked=${selected} disabled=${!!unavailable} onChange=${onPick} />
    <span>${label}${unavailable && html` <small class="reason">— ${unavailable}</small>`}</span>
  </label>`;
}

export default function Start({ query }) {
  const robots = useStore((s) => [...s.robots.values()]);
  const [fields, setFields] = useState(/** @type {any[] | null} */ (null));
  const [fieldId, setFieldId] = useState(query.field ? Number(query.field) : null);
  const [rows, setRows] = useState(/** @type {any | null} */ (null));
  const [row, setRow] = useState(query.row || "");
  const [robotId, setRobotId] = useState(query.robot ? Number(query.robot) : null);
  const [speed, setSpeed] = useState(DEFAULT_SPEED_MPS);
  const [stage, setStage] = useState("");
  const [error, setError] = useState("");
  const [sending, setSending] = useState(false);
  const [notSent, setNotSent] = useState("");

  useEffect(() => {
    const load = () =>
      Promise.all([loadFleet(), getAll("/fields")])
        .then(([, fs]) => {
          fs.forEach(putField);
          setFields(fs);
          if (fs.length === 1 && fieldId === null) setFieldId(fs[0].id);
        })
        .catch((err) => setError(err.message));
    load();
    return onCatchUp(load);
  }, []);

  useEffect(() => {
    if (fieldId === null) return;
    setRows(null);
    get(`/fields/${fieldId}/rows`)
      .then(setRows)
      .catch((err) => setError(err.message));
  }, [fieldId]);

  const robot = robots.find((r) => r.id === robotId);
  const robotReason = robot ? notOffered(robot) : "";
  const field = fields?.find((f) => f.id === fieldId);
  const rowInfo = rows?.rows.find((r) => r.name === row);
  const ready = field && row && robot && !robotReason && stage && speed;

  async function start() {
    if (!ready || !robot) return;
    setSending(true);
    setNotSent("");
    try {
      const run = await post(`/robots/${robot.id}/runs`, {
        field_id: field.id,
        row,
        speed_mps: speed,
        growth_stage: stage,
      });
      putCommand(run.command);
      const { command, ...record } = run;
      putRun({ ...record, field_name: field.name });
      navigate("/");
    } catch (err) {
      // not sent, or refused: say so with the server's reason; the person may retry
      setNotSent(err instanceof ApiError && err.notSent ? "Not sent: no answer from the server." : `Not started: ${err.message}`);
    } finally {
      setSending(false);
    }
  }

  const sorted = [...robots].sort((a, b) => (notOffered(a) ? 1 : 0) - (notOffered(b) ? 1 : 0) || a.name.localeCompare(b.name));
  return html`<main class="page start">
    <h1>Start a row</h1>
    ${error && html`<p class="notice error" role="alert">${error}</p>`}

    <${Step} n="1" title="Field" done=${!!field}>
      ${fields === null && !error && html`<p class="muted">Loading fields…</p>`}
      ${fields?.length === 0 && html`<p>No fields yet: an agronomist adds them through the API.</p>`}
      <div class="choices">
        ${(fields || []).map(
          (f) => html`<${Choice}
            key=${f.id}
            label=${`${f.name} (${f.crop})`}
            selected=${f.id === fieldId}
            onPick=${() => {
              setFieldId(f.id);
              setRow("");
            }}
          />`,
        )}
      </div>
    </${Step}>

    ${field &&
    html`<${Step} n="2" title="Row" done=${!!row}>
      ${rows === null && html`<p class="muted">Loading rows…</p>`}
      ${rows &&
      rows.rows.length > 0 &&
      html`<${FieldSchematic}
          field=${rows}
          onPickRow=${(r) => setRow(r.name)}
          selectedRow=${row}
          maxHeightPx=${360}
        />
        <label for="row-select">or pick from the list</label>
        <select id="row-select" value=${row} onChange=${(e) => setRow(e.currentTarget.value)}>
          <option value="">— a row —</option>
          ${rows.rows.map(
            (r) => html`<option value=${r.name}>
              row ${r.name}${r.length_m ? ` (${Math.round(r.length_m)} m)` : ""}${r.done ? " — done this season" : ""}
            </option>`,
          )}
        </select>`}
      ${rows &&
      rows.rows.length === 0 &&
      html`<label for="row-name">Row (this field has no rows mapped: type its name)</label>
        <input id="row-name" value=${row} maxlength="100" onInput=${(e) => setRow(e.currentTarget.value.trim())} />`}
    </${Step}>`}

    ${field &&
    row &&
    html`<${Step} n="3" title="Robot" done=${robot && !robotReason}>
      <div class="choices">
        ${sorted.map(
          (r) => html`<${Choice}
            key=${r.id}
            testid="robot-choice"
            label=${r.name}
            selected=${r.id === robotId}
            unavailable=${notOffered(r)}
            onPick=${() => setRobotId(r.id)}
          />`,
        )}
      </div>
      ${robot && robotReason && html`<p class="notice">${robot.name} can no longer take a run: ${robotReason}.</p>`}
    </${Step}>`}

    ${robot &&
    !robotReason &&
    html`<${Step} n="4" title="Speed and growth stage" done=${!!stage}>
      <div class="choices" role="radiogroup" aria-label="Speed">
        ${SPEEDS_MPS.map(
          (v) => html`<${Choice} key=${v} label=${`${v.toFixed(1)} m/s`} selected=${v === speed} onPick=${() => setSpeed(v)} />`,
        )}
      </div>
      <div class="choices" role="radiogroup" aria-label="Growth stage" style=${{ marginTop: "0.6rem" }}>
        ${GROWTH_STAGES.map(
          ([v, label]) => html`<${Choice} key=${v} label=${label} selected=${v === stage} onPick=${() => setStage(v)} />`,
        )}
      </div>
    </${Step}>`}

    ${ready &&
    html`<${Step} n="5" title="Pre-flight check" done=${false}>
      <dl class="summary" data-testid="preflight">
        <dt>Row</dt>
        <dd>${field.name}, row ${row}${rowInfo?.length_m ? ` (${Math.round(rowInfo.length_m)} m)` : ""}${rowInfo?.done ? " — already done this season" : ""}</dd>
        <dt>Robot</dt>
        <dd>${robot.name}, ${speed.toFixed(1)} m/s, ${stage} season</dd>
        <dt>Battery</dt>
        <dd class=${"check " + ((robot.battery_pct ?? 0) >= LOW_BATTERY_PCT ? "ok" : "bad")}>
          ${robot.battery_pct === null ? "unknown" : `${Math.round(robot.battery_pct)} %`}
          ${(robot.battery_pct ?? 0) < LOW_BATTERY_PCT && " — low: it may not finish the row"}
        </dd>
        <dt>Model</dt>
        <dd>${robot.model_version ?? "none reported"}</dd>
        <dt>Perception</dt>
        <dd class=${"check " + (robot.model_healthy ? "ok" : "bad")}>
          ${robot.model_healthy ? "healthy" : "the model faulted: the robot will not drive well"}
        </dd>
        <dt>Link</dt>
        <dd class=${"check " + (robot.connected && Date.now() - (robot.heard_ms ?? 0) < LINK_FRESH_MS ? "ok" : "bad")}>
          ${robot.connected ? "online" : "down"} · <${Age} ms=${robot.heard_ms} prefix="last heard " always />
        </dd>
      </dl>
      <div class="buttons" style=${{ marginTop: "1rem" }}>
        <${GatedButton}
          role="agronomist"
          what="start rows"
          class="primary"
          testid="start-run"
          busy=${sending}
          onClick=${start}
        >
          ${sending ? "Starting…" : `Start ${robot.name} on row ${row}`}
        </${GatedButton}>
        ${notSent &&
        html`<p class="notice error" role="alert" data-testid="start-error">
          ${notSent}
          <button type="button" class="btn small" onClick=${start}>Retry</button>
        </p>`}
      </div>
    </${Step}>`}
  </main>`;
}
